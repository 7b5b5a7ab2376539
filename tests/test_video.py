"""Video of a run (issue 16): `reproduce --video`, `animate`, `view`. Rendered offscreen with
MuJoCo's own renderer (EGL here); the checks read the written files back (ffmpeg, Pillow) and
MuJoCo's segmentation images, which say which object each pixel shows."""
from __future__ import annotations

import numpy as np
import pytest

from jaxhybrid.app import cli, config, recording, render, video
from conftest import SHORT


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """One reproduce run (8 s, contact at ~4.45 s) with its video, shared by the tests here."""
    out = tmp_path_factory.mktemp("video") / "run"
    cfg = out.parent / "short.toml"
    cfg.write_text(config.to_toml(config.resolve(SHORT)))
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out), "--runs", "paper", "--no-figures",
                     "--video"]) == 0
    return out


def test_reproduce_video_writes_a_playable_mp4(run_dir):
    import imageio_ffmpeg
    path = run_dir / "paper.mp4"
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    assert meta["size"] == render.SIZE and meta["fps"] == pytest.approx(render.FPS)
    frames = [np.frombuffer(f, np.uint8).reshape(render.SIZE[1], render.SIZE[0], 3) for f in reader]
    # recorded at 0, 0.01, ..., 7.99 s; 30 frames/s from t = 0 to the last record: 240 frames
    assert len(frames) == len(recording.frame_indices(np.arange(800) * 0.01, render.FPS, 1.0)) == 240
    first, mid, last = (frames[i].astype(float) for i in (0, len(frames) // 2, -1))
    assert first.std() > 20  # not a blank image
    # the scene moves: the arm approaches and traces the path (far above the codec's noise, ~1)
    assert np.abs(mid - first).mean() > 2 and np.abs(last - mid).mean() > 2


def test_frames_show_the_arm_moving(run_dir):
    """Segmentation: a visible share of the pixels is the arm's geoms (bodies other than the
    world), and which pixels they are changes between the first and the last frame."""
    import mujoco
    rec = recording.load_recording(run_dir)
    model = render.Painter(rec).model
    seg = list(render.frames(rec, size=(320, 240), fps=1.0, segmentation=True))
    assert len(seg) == 8  # t = 0, 1, ..., 7 s (the record ends at 7.99 s)
    masks = []
    for s in seg:
        obj, kind = s[..., 0], s[..., 1]
        geom = (kind == mujoco.mjtObj.mjOBJ_GEOM) & (obj >= 0)
        body = np.where(geom, model.geom_bodyid[np.clip(obj, 0, model.ngeom - 1)], -1)
        masks.append(body > 0)
    assert all(m.mean() > 0.01 for m in masks)  # the arm is in every frame
    assert (masks[0] ^ masks[-1]).mean() > 0.002  # ... and it moved


def test_frame_indices_closed_form():
    t = 0.01 * np.arange(300)  # 3 s recorded at 100 Hz (t[-1] = 2.99 s)
    k = recording.frame_indices(t, fps=10.0, speed=1.0)
    np.testing.assert_array_equal(k, 10 * np.arange(30))  # frames at 0, 0.1, ..., 2.9 s
    k2 = recording.frame_indices(t, fps=10.0, speed=2.0)  # twice real time: every 0.2 s of the run
    np.testing.assert_array_equal(k2, 20 * np.arange(15))


def test_animate_gif_and_errors(run_dir, tmp_path, capsys):
    from PIL import Image
    gif = tmp_path / "paper.gif"
    assert cli.main(["animate", str(run_dir), "--out", str(gif), "--fps", "2", "--size", "160x120"]) == 0
    with Image.open(gif) as im:
        assert im.size == (160, 120) and im.n_frames == 16
    capsys.readouterr()
    for argv, field in [(["--run", "paperr"], "--run 'paperr'"), (["--out", "x.avi"], "--out"),
                        (["--size", "641x480"], "--size"), (["--size", "big"], "--size"), (["--fps", "0"], "--fps")]:
        assert cli.main(["animate", str(run_dir), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0], err
    assert "did you mean 'paper'" in (cli.main(["animate", str(run_dir), "--run", "paperr"]) == 2
                                       and capsys.readouterr().err)
    assert cli.main(["animate", str(tmp_path / "nowhere")]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_view_without_a_display_says_so(run_dir, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(video.sys, "platform", "linux")
    assert cli.main(["view", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxhybrid view: display error: no display") and "animate" in err


def test_decorations_path_trace_and_force_arrow(run_dir):
    """The drawn overlay: the desired path's segments on the true surface (p_d projected: the
    paper's p_d lies 20 mm in front of it), the path so far up to the instant, and an arrow
    outside the surface along the measured force that ends at the tool tip (beside it, across the
    line of sight, once a camera is chosen), FORCE_SCALE m at the largest f_d."""
    import mujoco
    rec = recording.load_recording(run_dir)
    painter = render.Painter(rec)

    def drawn(k):
        scn = mujoco.MjvScene(painter.model, 5000)
        scn.ngeom = 0
        painter.decorate(scn, k)
        return [scn.geoms[i] for i in range(scn.ngeom)]

    arrow = mujoco.mjtGeom.mjGEOM_ARROW
    before = drawn(100)  # t = 1 s, before contact (~4.45 s): no force, no arrow
    assert all(g.type != arrow for g in before)
    assert np.linalg.norm(rec.f[100]) == 0.0
    k = 700  # t = 7 s, in contact
    geoms = drawn(k)
    (a,) = [g for g in geoms if g.type == arrow]
    f_w = rec.f[k]  # the paper's base frame is the world
    length = render.FORCE_SCALE * np.linalg.norm(f_w) / np.abs(rec.f_d).max()
    np.testing.assert_allclose(a.mat.reshape(3, 3)[:, 2], f_w / np.linalg.norm(f_w), atol=1e-5)  # along f ...
    np.testing.assert_allclose(a.pos + length * a.mat.reshape(3, 3)[:, 2], rec.p[k], atol=1e-6)  # ... to the tip
    assert a.size[2] == pytest.approx(length, rel=1e-5)
    from jaxhybrid.app.scene import surface_of
    kind, c, axis, r = surface_of(rec.cfg)  # the true cylinder in b (the paper's b is the world)
    c, axis, r = np.asarray(c, float), np.asarray(axis, float) / np.linalg.norm(axis), float(r)
    radial = lambda q: np.linalg.norm((q - c) - np.outer((q - c) @ axis, axis), axis=1)
    assert np.all(radial(a.pos[None]) > r + 0.5 * length)  # its tail outside the cylinder
    painter.camera()  # with a camera, the arrow stands beside the tool (which would hide it), across the view
    (b,) = [g for g in drawn(k) if g.type == arrow]
    shift = b.pos - a.pos
    assert np.linalg.norm(shift) == pytest.approx(render.ARROW_OFFSET, rel=1e-5)
    assert abs(shift @ f_w) < 1e-6 * np.linalg.norm(f_w) and abs(shift @ (painter.eye - rec.p[k])) < 1e-5
    def lines(gs, color):
        return [g for g in gs if g.type == mujoco.mjtGeom.mjGEOM_LINE and tuple(g.rgba) == pytest.approx(color)]

    path = lines(geoms, render.PATH_COLOR)  # the whole desired path, at every instant
    assert len(path) == len(lines(before, render.PATH_COLOR))
    assert render.PATH_SEGMENTS - 1 <= len(path) <= 2 * render.PATH_SEGMENTS
    starts = np.array([g.pos for g in path])  # on the true cylinder (to float32 round-off), p_d is not
    np.testing.assert_allclose(radial(starts), r, atol=1e-5)
    assert np.min(np.abs(radial(rec.p_d) - r)) > 1e-3
    # the path so far: its segments end at the recorded tool positions, up to the instant
    trace = lines(geoms, render.TRACE_COLOR)
    assert len(lines(before, render.TRACE_COLOR)) < len(trace) < len(lines(drawn(k + 99), render.TRACE_COLOR))
    ends = np.array([g.pos + g.mat.reshape(3, 3)[:, 2] * g.size[2] for g in trace])
    np.testing.assert_allclose(ends[-1], rec.p[k], atol=1e-5)


def test_report_links_the_video(run_dir):
    md = (run_dir / "report.md").read_text()
    video_part = md.split("## Video", 1)[1].split("\n## ", 1)[0]
    assert "[paper.mp4](paper.mp4)" in video_part
