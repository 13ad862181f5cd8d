"""``envs.make(name, split=..., **overrides)`` and the gymnasium registrations (``gymnasium.make("jvf/Drawer-v0")``)."""

from __future__ import annotations

from envs import splits, tasks
from envs.core import EnvError, TabletopEnv

ENV_NAMES = tasks.TASK_NAMES  # drawer, pick, place, stack


def make(name: str, split: str = "train", **overrides) -> TabletopEnv:
    """Build an env by name. Unknown names or splits raise ``EnvError`` listing the known ones.

    ``split`` is a scene split (train, heldout_color, heldout_layout, heldout_light). The language split
    ``heldout_paraphrase`` uses train scenes; pass it to ``envs.language`` when rendering instruction text.
    """
    if name not in ENV_NAMES:
        raise EnvError(f"unknown env {name!r}; known envs: {', '.join(ENV_NAMES)}")
    if split == "heldout_paraphrase":
        split = "train"
    if split not in splits.SPLITS:
        raise EnvError(f"unknown split {split!r}; known splits: {', '.join(splits.SPLITS)}, heldout_paraphrase")
    return TabletopEnv(name, split, **overrides)


def register_gymnasium() -> None:
    """Register jvf/Drawer-v0, jvf/Pick-v0, jvf/Place-v0, jvf/Stack-v0 with gymnasium (idempotent)."""
    import gymnasium

    for name in ENV_NAMES:
        env_id = f"jvf/{name.capitalize()}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="envs.gym_env:JvfGymEnv", kwargs={"task": name},
                               max_episode_steps=None)
