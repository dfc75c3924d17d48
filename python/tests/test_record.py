"""cknet.record against a real Gymnasium env: the layout `cknet import` reads, resumption, bad input."""

import json
import os
import struct
import subprocess

import numpy as np
import pytest

from cknet.record import Recorder, record_gym

gym = pytest.importorskip("gymnasium")


def png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


def read_csv(path):
    with open(path) as f:
        header = f.readline().strip().split(",")
        rows = [[float(v) for v in line.split(",")] for line in f if line.strip()]
    return header, np.array(rows)


def test_pendulum_episodes_are_written_in_the_import_layout(tmp_path):
    out = tmp_path / "rec"
    record_gym("Pendulum-v1", 2, out, seed=3, max_steps=5, progress=False)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["name"] == "pendulum"
    assert meta["dt"] == pytest.approx(0.05)
    assert meta["controls"] == [{"name": "torque", "low": -2.0, "high": 2.0}]
    episodes = sorted(p for p in os.listdir(out) if p.startswith("episode-"))
    assert episodes == ["episode-00000", "episode-00001"]
    for ep in episodes:
        d = out / ep
        frames = sorted(p for p in os.listdir(d) if p.endswith(".png"))
        assert frames == [f"{i:06d}.png" for i in range(6)]
        assert png_size(d / frames[0]) == (500, 500)
        header, controls = read_csv(d / "controls.csv")
        assert header == ["torque"] and controls.shape == (5, 1)
        assert np.all(np.abs(controls) <= 2.0)
        header, states = read_csv(d / "states.csv")
        assert header == ["cos_theta", "sin_theta", "theta_dot"] and states.shape == (6, 3)
        np.testing.assert_allclose(states[:, 0] ** 2 + states[:, 1] ** 2, 1.0, atol=1e-5)
    # The two episodes start from their own seeds.
    assert not np.array_equal(read_csv(out / episodes[0] / "states.csv")[1],
                              read_csv(out / episodes[1] / "states.csv")[1])


def test_a_resumed_recording_writes_what_an_uninterrupted_one_does(tmp_path):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    record_gym("Pendulum-v1", 3, whole, max_steps=6, progress=False)
    record_gym("Pendulum-v1", 1, resumed, max_steps=6, progress=False)
    first = (resumed / "episode-00000" / "controls.csv").read_text()
    record_gym("Pendulum-v1", 3, resumed, max_steps=6, progress=False)
    assert (resumed / "episode-00000" / "controls.csv").read_text() == first
    episodes = sorted(p for p in os.listdir(resumed) if p.startswith("episode-"))
    assert episodes == ["episode-00000", "episode-00001", "episode-00002"]
    for ep in episodes:
        for name in ("controls.csv", "states.csv", "000003.png"):
            assert (resumed / ep / name).read_bytes() == (whole / ep / name).read_bytes(), (ep, name)


def test_bad_steps_are_refused_and_leave_no_episode(tmp_path):
    rec = Recorder(tmp_path, "arm", 0.1, [("torque", -1.0, 1.0)])
    frame = np.zeros((8, 8, 3), np.uint8)
    rec.begin()
    rec.step(frame, [0.5])
    with pytest.raises(ValueError, match=r"step 1: control .* not finite"):
        rec.step(frame, [float("nan")])
    with pytest.raises(ValueError, match=r"step 1: torque = 1.5 is outside \[-1.0, 1.0\]"):
        rec.step(frame, [1.5])
    with pytest.raises(ValueError, match=r"frame 1: shape \(4, 4, 3\)"):
        rec.step(np.zeros((4, 4, 3), np.uint8), [0.0])
    rec.close()
    assert not [p for p in os.listdir(tmp_path) if p.startswith("episode-")]
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".partial")]


@pytest.mark.skipif(not os.environ.get("CKNET_BIN"), reason="CKNET_BIN (the cknet binary) is not set")
def test_a_recording_imports(tmp_path):
    rec = tmp_path / "rec"
    record_gym("Pendulum-v1", 3, rec, max_steps=4, progress=False)
    data = tmp_path / "data"
    done = subprocess.run([os.environ["CKNET_BIN"], "import", "--from", str(rec), "--out", str(data),
                           "--size", "16x16", "--gray", "--split", "0.34,0.33", "--quiet"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "3 episodes" in done.stdout, done.stdout
    for split in ("train", "val", "test"):
        assert (data / f"{split}.safetensors").exists()
