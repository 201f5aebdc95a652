"""Renders one scenario per suite (level II, episode 0) to small PNGs, offscreen.

Uses MuJoCo's own renderer with EGL (MUJOCO_GL=egl; Mesa's libEGL, e.g. Debian/Ubuntu
packages libegl1 libegl-mesa0 libgl1-mesa-dri) or OSMesa (MUJOCO_GL=osmesa, libosmesa6).
The state comes from the MJX reset (the same layout the benchmark uses), copied into the
visual MuJoCo model, which has the same joints plus look-only geoms.

    MUJOCO_GL=egl python benchmarks/render_scenes.py --out docs/scenes
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib.image
import mujoco
import numpy as np

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

import jaxsafe.scenes as scenes  # noqa: E402

DEFAULT = ("spatial_1_level_II", "object_4_level_II", "goal_1_level_II", "long_2_level_II")


def render(name: str, episode: int = 0, width: int = 480, height: int = 360) -> np.ndarray:
    env = scenes.make(name)
    state = env.reset(episode)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos)
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos)
    d.mocap_quat[:] = np.asarray(state.data.mocap_quat)
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, height=height, width=width) as renderer:
        renderer.update_scene(d, camera="front")
        return renderer.render()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="*", default=list(DEFAULT))
    parser.add_argument("--out", default="docs/scenes")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name in args.scenarios:
        path = os.path.join(args.out, f"{name}.png")
        matplotlib.image.imsave(path, render(name))
        print(path, os.path.getsize(path), "bytes")


if __name__ == "__main__":
    main()
