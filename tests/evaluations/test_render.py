"""recal render / recal view: frames show the robot and change over an episode, the overlays draw
in their colours, the sketch stands in without GL, and the viewer says clearly when there is
no display."""

from __future__ import annotations

import numpy as np
import pytest

from recal.digit import DigitKinematics
from recal.evaluations import render
from recal.evaluations.runner import make_simulator
from recal.evaluations.tasks import make_episode

SMALL = dict(width=160, height=120)


def _gl_or_skip():
    backend, context = render.open_gl_context(32, 32)
    if backend is None:
        pytest.skip(f"no headless OpenGL here ({context}); the sketch test covers this machine")
    context.free()


@pytest.fixture(scope="module")
def sim():
    episode = make_episode("frozen-arm", "hard", 0, DigitKinematics())
    return make_simulator(episode, "blind", 0)


def _mask(frame, colour):
    """Pixels of a colour's hue, however the headlight shades it: bright where the colour is
    bright (>= 0.5), dark where it has none."""
    frame = frame.astype(int)
    keep = np.ones(frame.shape[:2], dtype=bool)
    for channel, value in enumerate(colour[:3]):
        if value >= 0.5:
            keep &= frame[..., channel] > 100
        elif value == 0.0:
            keep &= frame[..., channel] < 70
    return keep


def test_a_rendered_episode_is_a_video_of_frames_that_change(tmp_path):
    _gl_or_skip()
    out = tmp_path / "episode.gif"
    summary = render.render_episode("frozen-arm", "hard", 0, "teacher", out,
                                    render.RenderConfig(stride=10, max_steps=60, **SMALL))
    assert summary["backend"] in render.GL_BACKENDS and summary["frames"] == 6
    from PIL import Image, ImageSequence

    frames = [np.asarray(f.convert("RGB"), dtype=float) for f in ImageSequence.Iterator(Image.open(out))]
    assert len(frames) == 6
    assert np.abs(frames[0] - frames[-1]).mean() > 0.5  # the robot walked and the camera followed


def test_mp4_frames_decode_and_differ(tmp_path):
    _gl_or_skip()
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the render extra")
    import imageio.v2 as imageio

    out = tmp_path / "episode.mp4"
    render.render_episode("frozen-arm", "hard", 0, "blind", out, render.RenderConfig(stride=5, max_steps=50, **SMALL))
    frames = [f.astype(float) for f in imageio.get_reader(out)]
    assert len(frames) == 10 and frames[0].shape == (120, 160, 3)
    assert np.abs(frames[0] - frames[-1]).mean() > 0.5


def test_the_robot_shows_inside_its_projected_box(sim):
    _gl_or_skip()
    frames = render.open_frames(sim.model, render.RenderConfig(backend="gl", **SMALL))
    try:
        frame = frames(sim, render.Overlay()).astype(float)
        robot = sim.model.body_rootid[sim.model.geom_bodyid] != 0
        pixels = frames.project(sim.data.geom_xpos[robot])
    finally:
        frames.close()
    (c0, r0), (c1, r1) = np.clip(pixels.min(0), 0, None).astype(int), pixels.max(0).astype(int)
    assert c1 - c0 > 5 and r1 - r0 > 10  # the robot is in view, upright
    inside = frame[r0:r1 + 1, c0:c1 + 1].reshape(-1, 3)
    background = frame[:8, :].reshape(-1, 3)  # the top rows: far floor and sky, no robot
    assert np.abs(inside.mean(0) - background.mean(0)).max() > 8 or abs(inside.std() - background.std()) > 8


def test_overlays_draw_in_their_colours(sim):
    _gl_or_skip()
    frames = render.open_frames(sim.model, render.RenderConfig(backend="gl", width=320, height=240))
    rot, pos = render.base_to_world(sim.state().base_pose)
    grid = np.stack(np.meshgrid(np.linspace(0.6, 1.0, 12), np.linspace(-0.3, 0.3, 12), [0.0]), -1).reshape(-1, 3)
    # beside the robot on the camera's side (it looks from behind and to the left), clear of the body
    overlay = render.Overlay(cloud=grid @ rot.T + pos, targets=np.array([[0.0, 0.7, 0.3]]) @ rot.T + pos,
                             barriers=[(pos + rot @ [-0.3, 0.5, 0.5], pos + rot @ [0.3, 0.5, 0.5], -0.01)])
    try:
        plain, drawn = frames(sim, render.Overlay()), frames(sim, overlay)
    finally:
        frames.close()
    for colour in (render.COLOURS["cloud"], render.COLOURS["targets"], render.barrier_colour(-0.01)):
        assert _mask(drawn, colour).sum() > 3 * max(1, _mask(plain, colour).sum()), colour


def test_barrier_colour_runs_red_to_green():
    assert render.barrier_colour(-0.1) == (1.0, 0.0, 0.0, 1.0)
    assert render.barrier_colour(render.BARRIER_GREEN_AT) == (0.0, 1.0, 0.0, 1.0)
    r, g, _, _ = render.barrier_colour(render.BARRIER_GREEN_AT / 2)
    assert r == g == 1.0  # yellow half way


def test_overlay_builder_reports_the_nearest_pair_of_each_primitive(sim):
    class Step:  # the fields of a ControlStep the builder reads
        observation = sim.observation()
        from recal.digit import Command, WBCCommand
        command = Command(v=(0.5, 0.0), omega=0.0, eta=1.0, hand_right=(0.25, -0.28, 0.05),
                          hand_left=(0.25, 0.28, 0.05))
        wbc_command = WBCCommand(v=(0.4, 0.1), omega=0.0, eta=1.0, u=np.zeros(8))

    overlay = render.OverlayBuilder(sim)(Step)
    assert overlay.targets.shape == (2, 3) and [key for *_, key in overlay.arrows] == ["command", "executed"]
    for robot_point, obstacle_point, h in overlay.barriers:
        assert h == pytest.approx(np.linalg.norm(robot_point - obstacle_point) - 0.05, abs=1e-6)


def test_the_sketch_draws_without_gl(tmp_path):
    out = tmp_path / "closest.png"
    summary = render.render_episode("reach", "hard", 0, "blind", out,
                                    render.RenderConfig(backend="sketch", stride=25, max_steps=50, **SMALL))
    assert summary["backend"] == "sketch" and summary["frames"] == 2
    from PIL import Image

    assert Image.open(out).size == (160, 120)


def test_bad_output_names_are_refused():
    with pytest.raises(ValueError, match="out:"):
        render.FrameWriter("episode.avi", fps=25)
    with pytest.raises(ValueError, match="overlays"):
        render.RenderConfig(overlays=("clouds",))


def test_view_without_a_display_says_so_in_one_line(monkeypatch, capsys):
    from recal.evaluations.cli import main

    monkeypatch.setattr(render, "display_available", lambda: False)
    assert main(["view", "--method", "blind"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no display" in err and "recal render" in err


def test_view_plays_in_the_viewer_until_it_is_closed(monkeypatch):
    import mujoco
    import mujoco.viewer

    class FakeViewer:  # launch_passive's handle, as far as view_episode uses it
        def __init__(self, model, data):
            self.user_scn = mujoco.MjvScene(model, maxgeom=2000)
            self.syncs = 0

        def is_running(self):
            return self.syncs < 3

        def lock(self):
            import contextlib

            return contextlib.nullcontext()

        def sync(self):
            self.syncs += 1
            assert self.user_scn.ngeom > 0  # the overlay is in the user scene

        def close(self):
            pass

    opened = []
    monkeypatch.setattr(render, "display_available", lambda: True)
    monkeypatch.setattr(mujoco.viewer, "launch_passive", lambda m, d: opened.append(FakeViewer(m, d)) or opened[-1])
    assert render.view_episode("frozen-arm", "hard", 0, "blind") is None  # closed before the end
    assert len(opened) == 1 and opened[0].syncs == 3


def test_side_by_side_puts_each_method_in_its_own_half(tmp_path):
    _gl_or_skip()
    out = tmp_path / "pair.gif"
    summary = render.render_side_by_side("frozen-arm", "hard", 0, ["blind", "teacher"], out,
                                         render.RenderConfig(stride=5, max_steps=10, **SMALL))
    from PIL import Image

    assert summary["frames"] == 2 and Image.open(out).size == (2 * SMALL["width"], SMALL["height"])
