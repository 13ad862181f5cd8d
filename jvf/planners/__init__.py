"""Planners with one signature: plan(models, planner_state, obs, goal, key) -> (chunk [H, 7], planner_state, info).

Build one with ``make_planner(cfg)`` (CEMConfig / SelectConfig / GuidedConfig / BCConfig); models = ``Models`` (see
common).
"""
from jvf.planners import bc, cem, guided, select
from jvf.planners.bc import BCConfig
from jvf.planners.cem import CEMConfig
from jvf.planners.common import Models, from_jvf, hold_chunk
from jvf.planners.guided import GuidedConfig
from jvf.planners.select import SelectConfig

_KINDS = ((cem, CEMConfig), (select, SelectConfig), (guided, GuidedConfig), (bc, BCConfig))


def make_planner(cfg):
    """cfg -> plan(models, planner_state, obs, goal, key) for the matching planner."""
    for mod, cls in _KINDS:
        if isinstance(cfg, cls):
            return mod.make_planner(cfg)
    raise ValueError(f"unknown planner config type {type(cfg).__name__}")


def init_state(cfg):
    for mod, cls in _KINDS:
        if isinstance(cfg, cls):
            return mod.init_state(cfg)
    raise ValueError(f"unknown planner config type {type(cfg).__name__}")


__all__ = ["bc", "cem", "select", "guided", "BCConfig", "CEMConfig", "SelectConfig", "GuidedConfig", "Models",
           "from_jvf", "hold_chunk", "make_planner", "init_state"]
