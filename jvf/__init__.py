"""jvf: JEPA, Value, Flow.

A frozen visual encoder and an action-conditioned latent predictor (V-JEPA 2-AC style) say which futures are
possible; a language-conditioned value function says which are desirable; a task-agnostic flow-matching prior
proposes action chunks; model-predictive control executes the best chunk and re-plans.
"""

__version__ = "0.1.0"
