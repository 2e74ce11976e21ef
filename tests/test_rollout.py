"""The rollout video (experiments.rollout, scripts/rollout.py): one frame per step plus the
reset, the panel's layout, the files written, and bad input as one line."""

import json

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import regrasp_env  # noqa: F401
from experiments import rollout as ro
from experiments.cli.rollout import main
from policies import load_policy


@pytest.fixture(scope="module")
def episode():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", render_mode="rgb_array",
                   render_overlay="all", info_level="full", end_on_failure=True)
    policy = load_policy("scripted", env)
    result = ro.record_rollout(env, policy, seed=1, title="test")
    # the same episode without rendering: same length and outcome
    plain = gym.make("NeedleRegrasp-v0", tracker="oracle", end_on_failure=True)
    obs, _ = plain.reset(seed=1)
    policy.reset()
    n = 0
    while True:
        obs, _, term, trunc, info = plain.step(policy.act(obs))
        n += 1
        if term or trunc:
            break
    env.close()
    plain.close()
    return result, n, info["is_success"]


def test_one_frame_per_step_and_the_reset(episode):
    result, n, success = episode
    assert (result.steps, result.success) == (n, success)
    assert len(result.frames) == n + 1 and len(result.errors) == len(result.phases) == n
    h, w = 256 * ro.SCALE + ro.PANEL_HEIGHT, 256 * ro.SCALE
    assert all(f.shape == (h, w, 3) and f.dtype == np.uint8 for f in result.frames)
    # the oracle's estimate is exact: zero error all along
    assert np.allclose(np.array(result.errors), 0.0, atol=1e-6)
    assert result.phases[0] in ("settle", "approach_far") and "release" in result.phases


def test_the_image_part_is_the_left_camera_enlarged():
    stereo = np.zeros((256, 512, 3), dtype=np.uint8)
    stereo[:, :256] = (10, 20, 30)                          # left
    stereo[:, 256:] = (200, 200, 200)                       # right
    frame = ro.compose_frame(stereo, [(1.0, 10.0)], "approach", 1, 150, "", "")
    # a corner away from the text is the left image's colour, not the right's
    np.testing.assert_array_equal(frame[200, 300], (10, 20, 30))


def _gif_seconds(path):
    """Total display time of a GIF (identical consecutive frames are merged into one)."""
    with Image.open(path) as im:
        total = 0
        for i in range(im.n_frames):
            im.seek(i)
            total += im.info["duration"]
    return total / 1000


def test_video_files(tmp_path, episode):
    result, _, _ = episode
    gif = tmp_path / "a.gif"
    ro.write_video(gif, result.frames[:5], hold_last=2)
    assert _gif_seconds(gif) == pytest.approx(7 / ro.FPS)
    frames = tmp_path / "frames"
    ro.write_video(frames, result.frames[:3])
    assert sorted(p.name for p in frames.iterdir()) == [f"frame_{i:04d}.png" for i in range(3)]
    with pytest.raises(ValueError, match="no frames"):
        ro.write_video(gif, [])


def test_environment_must_render_and_report_errors():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", info_level="full")
    with pytest.raises(ValueError, match="render_mode"):
        ro.record_rollout(env, load_policy("scripted", env), 0)
    env.close()


@pytest.mark.slow
def test_command_line_writes_the_video_and_a_still(tmp_path, capsys):
    out, still = tmp_path / "r.gif", tmp_path / "s.png"
    assert main(["--tracker", "oracle", "--seed", "2", "--keypoint-noise-px", "0",
                 "--ee-pos-noise-mm", "0", "--ee-rot-noise-deg", "0", "--out", str(out),
                 "--still", str(still), "--still-step", "5"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["success"] and summary["frames"] == summary["steps"] + 1
    assert _gif_seconds(out) == pytest.approx((summary["frames"] + 15) / ro.FPS)
    with Image.open(still) as im:
        assert im.size == (256 * ro.SCALE, 256 * ro.SCALE + ro.PANEL_HEIGHT)


@pytest.mark.parametrize("argv, words", [
    (["--still", "x.jpg"], ["--still", ".png"]),
    (["--tracker", "nonsense"], ["nonsense"]),
    (["--policy", "nope.zip"], ["nope.zip"]),
    (["--out", "v.avi"], ["--out", ".avi", ".gif", ".mp4"]),
    (["--out", "v.PNG"], ["--out", ".png", "directory"]),
])
def test_bad_input_is_one_line(tmp_path, cli_fails, argv, words):
    out = tmp_path / "v.gif"
    argv = [str(tmp_path / a) if a in ("x.jpg", "v.avi", "v.PNG") else a for a in argv]
    cli_fails(main, ["--out", str(out), *argv], *words)   # a later --out replaces the first
    assert not out.exists() and not (tmp_path / "v.avi").exists()
    assert not (tmp_path / "v.PNG").exists()


def test_unwritable_output_is_one_line(tmp_path, cli_fails):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cli_fails(main, ["--out", str(blocker / "v.gif")], str(blocker))


# ------------------------------------------------------ interrupted, rerun: all or nothing
def _interrupt_after(monkeypatch, owner, name, calls, real_sigint=False):
    """Make ``owner.name`` do its work ``calls`` times, then write a stray partial file beside
    its target (as an interrupted write would) and stop with Ctrl-C (a real SIGINT, or a
    ``KeyboardInterrupt``)."""
    import os
    import signal

    real = getattr(owner, name)
    count = [0]

    def stop(*args, **kwargs):
        count[0] += 1
        if count[0] <= calls:
            return real(*args, **kwargs)
        target = args[1] if owner is Image.Image else args[0]   # (self, path) or (path, image)
        with open(target, "wb") as fh:
            fh.write(b"half")
        if real_sigint:
            os.kill(os.getpid(), signal.SIGINT)
        raise KeyboardInterrupt

    monkeypatch.setattr(owner, name, stop)


def test_an_interrupted_write_leaves_no_file_and_the_earlier_one(tmp_path, episode, monkeypatch):
    import cv2

    result, _, _ = episode
    gif, frames = tmp_path / "a.gif", tmp_path / "frames"
    ro.write_video(gif, result.frames[:2], hold_last=0)
    earlier = gif.read_bytes()
    with monkeypatch.context() as patch:
        _interrupt_after(patch, Image.Image, "save", 0)
        with pytest.raises(KeyboardInterrupt):
            ro.write_video(gif, result.frames[:5])
        _interrupt_after(patch, cv2, "imwrite", 2)
        with pytest.raises(KeyboardInterrupt):
            ro.write_video(frames, result.frames[:5])
    assert gif.read_bytes() == earlier and sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


def test_frames_written_again_are_the_new_episodes_only(tmp_path, episode):
    result, _, _ = episode
    frames = tmp_path / "frames"
    ro.write_video(frames, result.frames[:11])
    (frames / "notes.txt").write_text("mine")
    ro.write_video(frames, result.frames[:4])
    assert sorted(p.name for p in frames.iterdir()) == [
        *(f"frame_{i:04d}.png" for i in range(4)), "notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


@pytest.mark.parametrize("where", ["video", "still"])
def test_ctrl_c_while_writing_is_one_line_and_leaves_no_file(tmp_path, capsys, monkeypatch,
                                                             where):
    import cv2

    out, still = tmp_path / "r.gif", tmp_path / "s.png"
    if where == "video":   # a real SIGINT in the GIF's encoding
        _interrupt_after(monkeypatch, Image.Image, "save", 0, real_sigint=True)
    else:                  # the video is complete, the still is not: neither is kept
        _interrupt_after(monkeypatch, cv2, "imwrite", 0)
    try:
        code = main(["--tracker", "oracle", "--max-steps", "3", "--out", str(out), "--still",
                     str(still)])
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C left the command line as a KeyboardInterrupt (a traceback)")
    err = capsys.readouterr().err
    assert code == 130 and err.strip() == "interrupted: nothing written", err
    assert list(tmp_path.iterdir()) == []
