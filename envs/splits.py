"""Named splits for the generalisation metric: colours, layouts (object regions), lighting and floor texture.

``train`` is the nominal distribution. Each held-out split changes exactly one factor:
  - ``heldout_color``: blocks and bowls take colours from a palette never used in ``train``;
  - ``heldout_layout``: blocks and bowls swap sides of the table (blocks on the left, bowls on the right);
  - ``heldout_light``: a different key-light direction and intensity, a blue-grey floor with a checker texture.
(``heldout_paraphrase`` is a *language* split; it uses the ``train`` scene and is handled in ``envs.language``.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Every colour jvf knows; a split selects a subset by index. Names are what instructions say.
COLOR_NAMES = ("red", "green", "blue", "yellow", "purple", "orange", "cyan", "pink", "brown", "lime")
COLOR_RGB = np.array([
    (0.85, 0.12, 0.12), (0.10, 0.62, 0.20), (0.15, 0.30, 0.90), (0.95, 0.85, 0.10), (0.55, 0.20, 0.75),
    (1.00, 0.50, 0.05), (0.10, 0.80, 0.85), (1.00, 0.50, 0.72), (0.45, 0.27, 0.10), (0.65, 0.95, 0.20),
], np.float32)
TRAIN_COLORS = (0, 1, 2, 3, 4, 5)
HELDOUT_COLORS = (6, 7, 8, 9)


@dataclasses.dataclass(frozen=True)
class Split:
    name: str
    colors: tuple[int, ...]
    blocks_left: bool  # blocks on the -y half (train) or +y half (heldout_layout)
    light_dir: tuple[float, float, float]
    light_jitter: float
    light_intensity: tuple[float, float]
    floor_rgb: tuple[float, float, float]
    floor_checker: float  # 0: plain floor; > 0: checker contrast


SPLITS = {
    "train": Split("train", TRAIN_COLORS, True, (0.3, 0.2, -1.0), 0.15, (0.7, 0.9), (0.78, 0.74, 0.68), 0.0),
    "heldout_color": Split("heldout_color", HELDOUT_COLORS, True, (0.3, 0.2, -1.0), 0.15, (0.7, 0.9),
                           (0.78, 0.74, 0.68), 0.0),
    "heldout_layout": Split("heldout_layout", TRAIN_COLORS, False, (0.3, 0.2, -1.0), 0.15, (0.7, 0.9),
                            (0.78, 0.74, 0.68), 0.0),
    "heldout_light": Split("heldout_light", TRAIN_COLORS, True, (-0.6, 0.5, -0.8), 0.1, (0.45, 0.6),
                           (0.45, 0.5, 0.58), 0.25),
}
SCENE_SPLITS = tuple(SPLITS)
# Language split: train scenes, instructions phrased with held-out paraphrases.
LANGUAGE_SPLITS = ("train", "heldout_paraphrase")


def get_split(name: str) -> Split:
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; known splits: {', '.join(SPLITS)}")
    return SPLITS[name]
