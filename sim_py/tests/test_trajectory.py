"""Trajectory files under kills: a writer killed before its first episode leaves a file that
opens, and a merge keeps every episode some part holds readable, counting those none does."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from slotscope_sim import trajectory


def _episodes(pick, stem: str, seeds: list) -> None:
    w = trajectory.TrajectoryWriter(stem, "PickCube-v1", 50, "test")
    for seed in seeds:
        pick.reset(seed)
        for _ in range(3):
            pick.step(np.zeros(8, dtype=np.float32))
        w.add(pick, seed, json.dumps({"policy": "ckpt"}))
    w.close()


def _tear(h5: str) -> None:
    """What a kill inside an HDF5 write can leave: the file cut short."""
    with open(h5, "r+b") as f:
        f.truncate(96)


def test_a_writer_killed_before_its_first_episode_leaves_a_file_that_opens(tmp_path):
    stem = str(tmp_path / "episodes")
    code = (
        "import os, signal\n"
        "from slotscope_sim.trajectory import TrajectoryWriter\n"
        f"w = TrajectoryWriter({stem!r}, 'PickCube-v1', 50, 'test')\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = subprocess.run([sys.executable, "-c", code])
    assert p.returncode == -9
    with h5py.File(stem + ".h5", "r") as f:
        assert list(f) == []
    assert trajectory.readable(stem + ".h5") == []


def test_merge_keeps_the_last_readable_copy_and_counts_the_lost(pick, tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    _episodes(pick, a, [1, 2])
    _episodes(pick, b, [2, 3])
    assert sorted(trajectory.readable(b + ".h5")) == [(2, "ckpt"), (3, "ckpt")]
    out = str(tmp_path / "merged")
    assert trajectory.merge([a + ".h5", b + ".h5"], out) == (3, 0)

    _tear(b + ".h5")
    assert trajectory.readable(b + ".h5") == []
    # Seed 2 comes from a, seed 3 is in no readable part.
    assert trajectory.merge([a + ".h5", b + ".h5"], out) == (2, 1)
    with open(out + ".json") as f:
        kept = [(e["episode_seed"], e["episode_id"]) for e in json.load(f)["episodes"]]
    assert kept == [(1, 0), (2, 1)]
    with h5py.File(out + ".h5", "r") as f:
        assert sorted(f) == ["traj_0", "traj_1"]
        assert f["traj_1/actions"].shape == (3, 8)
    assert not os.path.exists(out + ".json.tmp")


def test_a_file_another_process_writes_is_refused_not_taken_for_torn(tmp_path):
    stem = str(tmp_path / "live")
    code = (
        "import sys, time\n"
        "from slotscope_sim.trajectory import TrajectoryWriter\n"
        f"w = TrajectoryWriter({stem!r}, 'PickCube-v1', 50, 'test')\n"
        "print('open', flush=True)\n"
        "time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "open"
        with pytest.raises(RuntimeError, match="open for writing in another process"):
            trajectory.readable(stem + ".h5")
    finally:
        p.kill()
        p.wait()
    assert trajectory.readable(stem + ".h5") == []
