"""Instruction templates and paraphrases. Instructions are data: a spec (task id, object indices) plus the text
rendered from it. Text is never parsed back into a spec.

Each task has 6 canonical *templates* and at least 20 *paraphrases*. The fixed language split:
  - ``train``: the 6 templates and the first 14 paraphrases;
  - ``heldout_paraphrase``: the remaining paraphrases (never used for training).
Placeholders: {a} is the colour of the manipulated block, {b} the colour of the target bowl or block.
"""

from __future__ import annotations

import numpy as np

from envs.splits import COLOR_NAMES

TEMPLATES = {
    "drawer": [
        "open the drawer", "pull the drawer open", "open the cabinet drawer", "slide the drawer out",
        "pull out the drawer", "open the drawer of the cabinet",
    ],
    "pick": [
        "pick up the {a} block", "lift the {a} block", "grab the {a} block", "pick the {a} block up",
        "raise the {a} block", "take the {a} block",
    ],
    "place": [
        "put the {a} block in the {b} bowl", "place the {a} block in the {b} bowl",
        "move the {a} block into the {b} bowl", "put the {a} block into the {b} bowl",
        "drop the {a} block in the {b} bowl", "set the {a} block in the {b} bowl",
    ],
    "stack": [
        "stack the {a} block on the {b} block", "put the {a} block on top of the {b} block",
        "place the {a} block on the {b} block", "stack the {a} block on top of the {b} block",
        "set the {a} block onto the {b} block", "put the {a} block on the {b} block",
    ],
}

PARAPHRASES = {
    "drawer": [
        "could you open the drawer", "please pull the drawer out", "get the drawer open",
        "yank the drawer open", "tug the drawer towards you", "draw the drawer out of the cabinet",
        "open up the drawer", "pull on the drawer handle until it opens", "i need the drawer open",
        "grab the handle and open the drawer", "make the drawer open", "extend the drawer",
        "slide open the drawer", "pull the cabinet drawer toward the robot",
        # held-out paraphrases from here on
        "would you mind opening the drawer", "drag the drawer outward", "the drawer should be open",
        "hook the handle and pull the drawer out", "give the drawer a pull so it opens",
        "withdraw the drawer from the cabinet", "open that drawer for me",
    ],
    "pick": [
        "please pick up the {a} block", "could you lift the {a} block", "get the {a} block off the table",
        "grasp the {a} block and lift it", "hold the {a} block up", "pick up the {a} cube",
        "lift up the {a} cube", "grab the {a} cube", "take hold of the {a} block and raise it",
        "i want the {a} block in the air", "raise the {a} cube off the table", "snatch the {a} block",
        "seize the {a} block", "pick the {a} cube up",
        # held-out
        "would you hoist the {a} block", "elevate the {a} block", "the {a} block should be lifted",
        "collect the {a} block from the table", "grip the {a} cube and pull it up",
        "fetch the {a} block", "hold up the {a} cube",
    ],
    "place": [
        "please put the {a} block in the {b} bowl", "could you place the {a} block into the {b} bowl",
        "drop the {a} cube in the {b} bowl", "move the {a} cube into the {b} bowl",
        "the {a} block goes in the {b} bowl", "put the {a} cube inside the {b} bowl",
        "transfer the {a} block to the {b} bowl", "carry the {a} block to the {b} bowl",
        "place the {a} cube in the {b} dish", "put the {a} block in the {b} dish",
        "take the {a} block and put it in the {b} bowl", "deposit the {a} block in the {b} bowl",
        "bring the {a} block to the {b} bowl", "set the {a} cube down in the {b} bowl",
        # held-out
        "would you drop the {a} block into the {b} bowl", "relocate the {a} block to the {b} bowl",
        "the {b} bowl should hold the {a} block", "pick up the {a} block and leave it in the {b} bowl",
        "stash the {a} cube in the {b} bowl", "lay the {a} block inside the {b} dish",
        "fill the {b} bowl with the {a} block",
    ],
    "stack": [
        "please stack the {a} block on the {b} block", "could you put the {a} cube on the {b} cube",
        "stack the {a} cube on the {b} cube", "place the {a} cube on top of the {b} cube",
        "the {a} block goes on top of the {b} block", "pile the {a} block on the {b} block",
        "put the {a} block onto the {b} block", "set the {a} cube on the {b} block",
        "build a tower with the {a} block on the {b} block", "move the {a} block onto the {b} block",
        "lift the {a} block and stack it on the {b} block", "place the {a} block atop the {b} block",
        "stack {a} on {b}", "put the {a} cube on top of the {b} block",
        # held-out
        "would you stack the {a} block onto the {b} cube", "pile the {a} cube onto the {b} cube",
        "the {b} block should have the {a} block on it", "rest the {a} block on the {b} block",
        "balance the {a} cube on the {b} cube", "cover the {b} block with the {a} block",
        "make a stack of the {a} block over the {b} block",
    ],
}

NUM_TRAIN_PARAPHRASES = 14
TASKS = ("drawer", "pick", "place", "stack")


def phrasings(task: str, split: str) -> list[str]:
    """The phrasings of ``task`` available in language split ``split`` (``train`` or ``heldout_paraphrase``)."""
    if task not in TEMPLATES:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    if split == "train":
        return TEMPLATES[task] + PARAPHRASES[task][:NUM_TRAIN_PARAPHRASES]
    if split == "heldout_paraphrase":
        return PARAPHRASES[task][NUM_TRAIN_PARAPHRASES:]
    raise ValueError(f"unknown language split {split!r}; known: train, heldout_paraphrase")


def render_text(task: str, a_color: int, b_color: int, *, phrasing: int = 0, split: str = "train") -> str:
    """Render an instruction's text: ``a_color``/``b_color`` index envs.splits.COLOR_NAMES (ignored where unused)."""
    options = phrasings(task, split)
    tmpl = options[phrasing % len(options)]
    return tmpl.format(a=COLOR_NAMES[int(a_color)], b=COLOR_NAMES[int(b_color)])


def sample_phrasing(rng: np.random.Generator, task: str, split: str = "train") -> int:
    return int(rng.integers(len(phrasings(task, split))))
