"""Your own scene, your own command: a wall across the path, a teleoperator who keeps pushing
forward, and the robot with and without the locomotion teacher in front of its blind WBC.

    python examples/walk_into_a_wall.py [OUT_DIR] [--steps N]

Prints each run's smallest clearance and contacts; writes OUT_DIR/<adapter>.gif (MuJoCo's
offscreen renderer, or the matplotlib sketch where no GL context opens).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import recal.digit as digit
from recal.evaluations.render import FrameWriter, OverlayBuilder, RenderConfig, open_frames
from recal.teachers import Blind, LocomotionTeacher


class PushForward:
    """A ``CommandSource``: 0.6 m/s straight ahead, hands in front at waist height, forever."""

    def command(self, t: float, base_pose: np.ndarray) -> digit.Command:
        return digit.Command(v=(0.6, 0.0), omega=0.0, eta=1.0, hand_right=(0.3, -0.25, 0.0),
                             hand_left=(0.3, 0.25, 0.0))

    def done(self) -> bool:
        return False


def run(adapter, steps: int, out: Path | None) -> dict:
    scene = digit.Scene()
    scene.add_wall("wall", start=(1.5, -1.5), end=(1.5, 1.5), height=2.0)
    sim = digit.DigitSimulator(scene, seed=0)
    controller = digit.CollisionAwareWBC(adapter, sim.wbc)
    config = RenderConfig(width=320, height=240, stride=5, azimuth=80.0, overlays=("barriers", "command"))
    frames = writer = None
    clearance, contacts = np.inf, 0  # clearance: over the drawn steps
    for step in digit.run_control_loop(sim, controller, PushForward(), steps):
        contacts += bool(step.result.collisions)
        if out is not None and step.index % config.stride == 0:
            if frames is None:
                frames, overlay = open_frames(sim.model, config), OverlayBuilder(sim, config.overlays)
                writer = FrameWriter(out, fps=1.0 / (sim.config.control_dt * config.stride))
            drawn = overlay(step)
            clearance = min(clearance, drawn.min_distance)
            writer.add(frames(sim, drawn))
    if writer is not None:
        writer.close()
        frames.close()
    return {"adapter": type(adapter).__name__, "x": round(float(sim.state().base_pose[0]), 3),
            "min_clearance_m": None if out is None else round(float(clearance), 3), "steps_in_contact": contacts}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", nargs="?", default="runs/examples", help="folder for the GIFs")
    parser.add_argument("--steps", type=int, default=250, help="control steps (50 per second)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    kin = digit.DigitKinematics()
    for adapter in (Blind(kin), LocomotionTeacher(kin)):
        print(run(adapter, args.steps, out / f"{type(adapter).__name__.lower()}.gif"))


if __name__ == "__main__":
    main()
