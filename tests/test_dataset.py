"""TrajectoryDataset: validation errors that name the field and sample, bit-exact npz, splits, collections."""

import dataclasses

import numpy as np
import pytest

from hybrid_felan.data import DatasetCollection, TrajectoryDataset, concatenate
from hybrid_felan.errors import DatasetError


def make(robot, rng, n=50, n_traj=5, **over):
    q = robot.random_configurations(n, rng)
    traj = np.repeat(np.arange(n_traj), n // n_traj)
    t = np.concatenate([np.arange(n // n_traj) * 0.01 for _ in range(n_traj)])
    fields = dict(
        t=t, q=q, v=rng.standard_normal((n, robot.nv)), a=rng.standard_normal((n, robot.nv)),
        tau=rng.standard_normal((n, robot.nv)), robot=robot.name, trajectory=traj,
        contact_forces={f: rng.standard_normal((n, 3)) for f in robot.contact_frames},
        extras={"imu_gyro": rng.standard_normal((n, 3)).astype(np.float32), "stance": rng.random((n, 4)) > 0.5},
        metadata={"seed": 7, "origin": "test", "nested": {"dt": 0.01}},
    )
    fields.update(over)
    return TrajectoryDataset(**fields)


def test_save_load_bit_exact(robots, rng, tmp_path):
    data = make(robots["b1"], rng)
    path = data.save(tmp_path / "d.npz")
    back = TrajectoryDataset.load(path)
    assert back.equals(data)
    for k in ("t", "q", "v", "a", "tau"):
        assert getattr(back, k).tobytes() == getattr(data, k).tobytes()
    assert back.extras["imu_gyro"].dtype == np.float32 and back.extras["stance"].dtype == bool
    assert back.metadata == data.metadata
    assert not (tmp_path / "d.npz.tmp").exists()


def test_validation_names_field_and_sample(robots, rng):
    robot = robots["b1"]
    good = make(robot, rng)
    v = good.v.copy()
    v[17, 3] = np.nan
    with pytest.raises(DatasetError, match=r"field v has a non-finite value at sample 17"):
        dataclasses.replace(good, v=v)
    with pytest.raises(DatasetError, match=r"field 'tau' must have shape \(50, n\)"):
        dataclasses.replace(good, tau=good.tau[:-1])
    with pytest.raises(DatasetError, match="must share their width"):
        dataclasses.replace(good, a=good.a[:, :-1])
    t = good.t.copy()
    t[23] = t[22]
    with pytest.raises(DatasetError, match=r"not strictly increasing at sample 23"):
        dataclasses.replace(good, t=t)
    forces = dict(good.contact_forces)
    forces["FL_foot"] = np.full((50, 3), np.inf)
    with pytest.raises(DatasetError, match=r"contact_forces\['FL_foot'\].*sample 0"):
        dataclasses.replace(good, contact_forces=forces)
    with pytest.raises(DatasetError, match="robot 'b1', not 'panda'"):
        good.check_robot(robots["panda"])
    q = good.q.copy()
    q[4, 3:7] = [0, 0, 0, 2.0]
    with pytest.raises(DatasetError, match="non-unit base quaternion at sample 4"):
        dataclasses.replace(good, q=q).check_robot(robot)
    assert good.check_robot(robot) is good


def test_time_may_restart_between_trajectories(robots, rng):
    data = make(robots["panda"], rng)
    assert len(data.trajectories) == 5 and data.t[10] == 0.0


def test_split_by_trajectory_keeps_trajectories_whole(robots, rng):
    data = make(robots["panda"], rng)
    train, test = data.split_by_trajectory([1, 3])
    assert set(test.trajectories) == {1, 3} and set(train.trajectories) == {0, 2, 4}
    assert len(train) + len(test) == len(data)
    a, b = data.split_by_trajectory(0.4, seed=2)
    assert not set(a.trajectories) & set(b.trajectories) and len(b.trajectories) == 2
    with pytest.raises(DatasetError, match=r"unknown trajectory indices \[9\]"):
        data.split_by_trajectory([9])
    first, later = data.split_by_time(0.7)
    assert len(first) == 35 and np.all(later.t >= 0.07 - 1e-12)


def test_concatenate_and_collection(robots, rng, tmp_path):
    b1a, b1b = make(robots["b1"], rng), make(robots["b1"], rng)
    both = concatenate([b1a, b1b])
    assert len(both) == 100 and len(both.trajectories) == 10
    np.testing.assert_array_equal(both.q[50:], b1b.q)
    withz1 = make(robots["b1_z1"], rng, contact_forces={})
    with pytest.raises(DatasetError, match="DatasetCollection"):
        concatenate([b1a, withz1])
    coll = DatasetCollection((b1a, withz1, b1b))
    assert coll.robots == ("b1", "b1_z1") and len(coll) == 150
    assert coll["b1_z1"].nv == 24
    back = DatasetCollection.load(coll.save(tmp_path / "coll"))
    assert back["b1"].equals(coll["b1"]) and back["b1_z1"].equals(withz1)
    with pytest.raises(DatasetError, match="robots: b1, b1_z1"):
        coll["go2"]


def test_load_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        TrajectoryDataset.load(tmp_path / "none.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(DatasetError, match="not a hybrid_felan data set"):
        TrajectoryDataset.load(tmp_path / "other.npz")
