"""docs/sample_drawer_episode.mcap opens under Foxglove's schema conventions and jvf's own schemas."""
from __future__ import annotations

import base64
from pathlib import Path

import numpy as np

from jvf import logs

SAMPLE = Path(__file__).resolve().parent.parent / "docs" / "sample_drawer_episode.mcap"


def test_sample_log_schemas_and_fields():
    ep = logs.read_log(SAMPLE)
    assert ep.error is None and logs.validate_schemas(ep) == []
    names = {t: ch.schema_name for t, ch in ep.channels.items()}
    assert names["/camera/image"] == "foxglove.CompressedImage"
    assert names["/tf"] == "foxglove.FrameTransform"
    assert names["/state"] == "jvf.State" and names["/action"] == "jvf.Action"
    assert names["/instruction"] == "jvf.Instruction" and names["/success"] == "jvf.Success"
    assert all(ch.message_encoding == "json" and ch.schema_encoding == "jsonschema" for ch in ep.channels.values())
    img = ep.topic("/camera/image")[0].data
    assert set(img) >= {"timestamp", "frame_id", "data", "format"} and img["format"] == "png"
    assert base64.b64decode(img["data"])[:8] == b"\x89PNG\r\n\x1a\n"
    tf = ep.topic("/tf")[0].data
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "ee"
    assert set(tf["rotation"]) == {"x", "y", "z", "w"}
    assert ep.info["env"] == "drawer" and ep.info["source"] == "data"
    assert ep.num_steps == 61 and ep.images().shape == (61, 64, 64, 3)
    assert np.isfinite(ep.states()).all() and ep.success is True
