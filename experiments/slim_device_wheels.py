"""Rewrite the device wheels in .whl/ (from ../shared/tools/device-wheels.sh) without the parts jvf never loads, so
the wheels, the MiniLM text table and the tree fit the device's 64 MiB upload together.

    python -m experiments.slim_device_wheels [.whl]

Dropped: MuJoCo Studio and the ImGui/ImPlot builds (``mujoco/experimental``, a GUI app; ``mujoco/__init__`` does not
import it), MJX's own test models (``mujoco/mjx/test_data``), and the kitchen textures and hand meshes of
gymnasium-robotics (jvf reads only ``kitchen_franka/franka_assets``). Idempotent; prints the sizes before and after.
"""
from __future__ import annotations

import glob
import os
import sys
import zipfile

DROP = ("mujoco/experimental/", "mujoco/mjx/test_data/", "/kitchen_franka/kitchen_assets/textures/",
        "gymnasium_robotics/envs/assets/stls/", "/assets/adroit_hand/", "/assets/hand/")


def slim(path: str) -> tuple[int, int]:
    before = os.path.getsize(path)
    with zipfile.ZipFile(path) as src:
        items = src.infolist()
        if not any(any(d in i.filename for d in DROP) for i in items):
            return before, before
        tmp = path + ".slim"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for item in items:
                if not any(d in item.filename for d in DROP):
                    dst.writestr(item, src.read(item.filename))
    os.replace(tmp, path)
    return before, os.path.getsize(path)


def main(argv=None) -> int:
    folder = (argv or sys.argv[1:] or [".whl"])[0]
    wheels = sorted(glob.glob(os.path.join(folder, "*.whl")))
    if not wheels:
        print(f"error: no wheels in {folder!r}; run ../shared/tools/device-wheels.sh first", file=sys.stderr)
        return 2
    total = 0
    for w in wheels:
        before, after = slim(w)
        total += after
        if after != before:
            print(f"{os.path.basename(w)}: {before / 2**20:.1f} -> {after / 2**20:.1f} MiB")
    print(f"{folder}: {total / 2**20:.1f} MiB in {len(wheels)} wheels")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
