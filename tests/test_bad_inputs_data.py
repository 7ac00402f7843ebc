"""Bad input to the data layer: every damaged data set, JSON side file and reference-data file ends in the
project's own error (DatasetError / ConfigError) with one line naming the file and the problem, never in a
Python traceback (BadZipFile, EOFError, zlib.error, KeyError, UnicodeDecodeError, JSONDecodeError,
ZeroDivisionError, IndexError, scipy's errors).

The fixed cases check the message; the hypothesis fuzz (about 4,000 examples in all, derandomised) checks that
construction, loading of corrupted bytes and the three loaders raise nothing but ``HybridFelanError`` and, where
they succeed, return what an independent check expects (a single flipped bit either fails or loads the original
bit for bit, because the zip's CRC-32 covers every array and the header).
"""

from __future__ import annotations

import io
import json
import re
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.io import savemat

from hybrid_felan.config import read_json
from hybrid_felan.data import (
    DatasetCollection, TrajectoryDataset, fit_panda_gaz2019_delay, load_delan_character, load_panda_gaz2019,
    load_sarcos, panda_gaz2019_reference,
)
from hybrid_felan.errors import ConfigError, DatasetError, HybridFelanError

N = 12
def fuzz(examples: int) -> settings:
    """Hypothesis settings of these tests: derandomised (reproducible in CI), no example database in the repo."""
    return settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _dataset(n: int = N, seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    return TrajectoryDataset(
        t=np.r_[np.arange(n // 2), np.arange(n - n // 2)] * 0.01, q=rng.normal(size=(n, 3)),
        v=rng.normal(size=(n, 3)), a=rng.normal(size=(n, 3)), tau=rng.normal(size=(n, 3)), robot="toy",
        trajectory=np.r_[np.zeros(n // 2, int), np.ones(n - n // 2, int)],
        contact_forces={"foot": rng.normal(size=(n, 3))},
        extras={"e": rng.normal(size=(n, 2)), "contact_state": rng.random(n) > 0.5, "label": np.array(["a"] * n)},
        metadata={"seed": seed, "nested": {"k": [1, 2]}},
    )


def _arrays(n: int = N) -> dict:
    """One trajectory's valid arrays (time strictly increasing)."""
    d = _dataset(n)
    return {"t": np.arange(n) * 0.01, "q": d.q, "v": d.v, "a": d.a, "tau": d.tau}


def _header(**h) -> np.ndarray:
    return np.frombuffer(json.dumps(h).encode(), dtype=np.uint8)


def _npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _zip_bytes(**members: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


# ---------------------------------------------------------------------- TrajectoryDataset.load
GOOD_HEADER = {"format_version": 1, "robot": "toy"}


def _write_case(path: Path, case: str) -> Path:
    """Write the damaged file of ``case`` at ``path``; return the path to load."""
    valid = _dataset().save(path.with_name("valid.npz")).read_bytes()
    base = _arrays()
    raw = {
        "zero-byte": b"",
        "truncated": valid[: len(valid) // 2],
        "truncated-tail": valid[:-10],
        "random-bytes": np.random.default_rng(1).bytes(400),
        "zip-not-npz": _zip_bytes(**{"readme.txt": b"hello"}),
        "zip-bad-npy-member": _zip_bytes(**{"header.npy": b"\x93NUMPY garbage"}),
    }
    if case in raw:
        path.write_bytes(raw[case])
        return path
    if case == "flipped-crc":  # one flipped byte inside the stored 'q' array: the zip's CRC-32 catches it
        k = valid.index(np.ascontiguousarray(base["q"]).tobytes()[:16])
        path.write_bytes(valid[:k] + bytes([valid[k] ^ 0x10]) + valid[k + 1:])
        return path
    if case == "npy":
        np.save(path.with_suffix(".npy"), base["q"])
        path.with_suffix(".npy").rename(path)
        return path
    if case == "pickle":
        np.savez(path, **base, header=_header(**GOOD_HEADER), **{"extras/o": np.array([{}] * N, dtype=object)})
        return path
    headers = {
        "no-header": None,
        "header-not-utf8": np.frombuffer(b"\xff\xfe{", np.uint8),
        "header-not-json": np.frombuffer(b"{robot: toy", np.uint8),
        "header-list": _header(),
        "header-no-robot": _header(format_version=1),
        "header-robot-int": _header(format_version=1, robot=5),
        "header-version-str": _header(format_version="1", robot="toy"),
        "header-version-new": _header(format_version=99, robot="toy"),
        "header-metadata-list": _header(format_version=1, robot="toy", metadata=[1]),
    }
    if case in headers:
        h = headers[case]
        if case == "header-list":
            h = np.frombuffer(b"[1, 2]", np.uint8)
        _npz(path, **base, **({} if h is None else {"header": h}))
        return path
    arrays = dict(base)
    extra = {}
    if case == "missing-q":
        del arrays["q"]
    elif case == "q-strings":
        arrays["q"] = np.full((N, 3), "x")
    elif case == "q-complex":
        arrays["q"] = base["q"] + 1j
    elif case == "q-wrong-rows":
        arrays["q"] = base["q"][:5]
    elif case == "t-nan":
        arrays["t"] = np.r_[base["t"][:3], np.nan, base["t"][4:]]
    elif case == "t-decreasing":
        arrays["t"] = np.arange(N)[::-1] * 0.01
    elif case == "trajectory-float":
        extra["trajectory"] = np.zeros(N)
    elif case == "force-strings":
        extra["contact_forces/foot"] = np.full((N, 3), "f")
    elif case == "extras-complex":
        extra["extras/e"] = np.ones(N, complex)
    elif case == "unknown-array":
        extra["trajectroy"] = np.zeros(N, int)
    else:
        raise AssertionError(case)
    _npz(path, **arrays, **extra, header=_header(**GOOD_HEADER))
    return path


LOAD_CASES = {
    "zero-byte": r"is empty \(0 bytes\)",
    "truncated": r"truncated or corrupted: BadZipFile",
    "truncated-tail": r"truncated or corrupted: BadZipFile",
    "random-bytes": r"is not an \.npz file \(neither a zip nor \.npy",
    "zip-not-npz": r"has no 'header': not a hybrid_felan data set",
    "zip-bad-npy-member": r"truncated or corrupted: ValueError",
    "flipped-crc": r"truncated or corrupted: BadZipFile: Bad CRC-32",
    "npy": r"is a single \.npy array, not an \.npz file",
    "pickle": r"holds an object array, which would need unpickling \(refused\)",
    "no-header": r"has no 'header'",
    "header-not-utf8": r"'header' is not UTF-8 JSON \(UnicodeDecodeError",
    "header-not-json": r"'header' is not UTF-8 JSON \(JSONDecodeError",
    "header-list": r"'header' must be a JSON object, got list",
    "header-no-robot": r"header has no 'robot'",
    "header-robot-int": r"header 'robot' must be a non-empty string, got 5",
    "header-version-str": r"'format_version' must be a non-negative integer, got '1'",
    "header-version-new": r"format version 99 > 1",
    "header-metadata-list": r"header 'metadata' must be a JSON object, got list",
    "missing-q": r"lacks fields \['q'\]",
    "q-strings": r"field 'q' must be a real numeric array, got dtype <U1",
    "q-complex": r"field 'q' must be a real numeric array, got dtype complex128",
    "q-wrong-rows": r"field 'q' must have shape \(12, n\)",
    "t-nan": r"field t has a non-finite value at sample 3",
    "t-decreasing": r"field 't' is not strictly increasing at sample 1",
    "trajectory-float": r"field 'trajectory' must be an integer array .* dtype float64",
    "force-strings": r"contact_forces\['foot'\] must be a real numeric array",
    "extras-complex": r"extras\['e'\] must be a bool, numeric \(not complex\) or text array, got dtype complex128",
    "unknown-array": r"unknown arrays \['trajectroy'\]",
}
"""Before this change 12 of these escaped as tracebacks: EOFError (zero-byte), BadZipFile (truncated, flipped
CRC), TypeError (npy), UnicodeDecodeError, JSONDecodeError, AttributeError (list header), KeyError (no robot),
TypeError (version / metadata), ValueError (string forces); three loaded silently (robot 5, complex extras,
an unknown array)."""


@pytest.mark.parametrize("case", sorted(LOAD_CASES))
def test_load_damaged_file_names_file_and_problem(tmp_path, case):
    path = _write_case(tmp_path / f"{case}.npz", case)
    with pytest.raises(DatasetError, match=re.escape(path.name)) as info:
        TrajectoryDataset.load(path)
    assert re.search(LOAD_CASES[case], str(info.value)), str(info.value)
    assert "\n" not in str(info.value)


def test_load_directory_and_missing_file(tmp_path):
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(DatasetError, match=r"d\.npz is a directory"):
        TrajectoryDataset.load(tmp_path / "d.npz")
    with pytest.raises(DatasetError, match=r"not found: .*nope\.npz"):
        TrajectoryDataset.load(tmp_path / "nope.npz")


def test_valid_round_trip_unchanged(tmp_path):
    """Every field kind (bool and text extras, 6-D wrenches, two trajectories) still saves and loads bit-exactly."""
    d = _dataset()
    d = TrajectoryDataset(**{k: getattr(d, k) for k in ("t", "q", "v", "a", "tau", "robot", "trajectory",
                                                        "extras", "metadata")},
                          contact_forces={"foot": np.ones((N, 6))})
    back = TrajectoryDataset.load(d.save(tmp_path / "ok"))
    assert back.equals(d) and back.extras["contact_state"].dtype == bool and back.extras["label"][0] == "a"


def test_collection_names_the_bad_file(tmp_path):
    _dataset().save(tmp_path / "a.npz")
    (tmp_path / "b.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(DatasetError, match=r"b\.npz is truncated or corrupted"):
        DatasetCollection.load(tmp_path)
    with pytest.raises(DatasetError, match=r"data set folder not found: .*nowhere"):
        DatasetCollection.load(tmp_path / "nowhere")
    (tmp_path / "b.npz").unlink()
    other = _dataset()
    TrajectoryDataset(**{k: getattr(other, k) for k in ("t", "q", "v", "a", "tau", "robot", "trajectory")}
                      ).save(tmp_path / "c.npz")
    with pytest.raises(DatasetError, match=re.escape(tmp_path.name) + r": .*same contact frames"):
        DatasetCollection.load(tmp_path)


# ---------------------------------------------------------------------- construction
CTOR_CASES = {
    "q-ragged": ({"q": [[1.0, 2.0], [3.0]]}, r"field 'q' is not a rectangular array"),
    "q-object": ({"q": np.full((N, 3), None)}, r"field 'q' must be a real numeric array, got dtype object"),
    "q-huge-int": ({"q": [[2 ** 70] * 3] * N}, r"field 'q' must be a real numeric array, got dtype object"),
    "q-width-0": ({"q": np.zeros((N, 0))}, r"field 'q' must have shape \(12, n\) with n > 0"),
    "t-none": ({"t": None}, r"field 't' must be a real numeric array"),
    "robot-int": ({"robot": 3}, r"field 'robot' must be a non-empty string, got 3"),
    "robot-empty": ({"robot": ""}, r"field 'robot' must be a non-empty string"),
    "forces-list": ({"contact_forces": [1]}, r"field 'contact_forces' must be a mapping \(dict\), got list"),
    "forces-complex": ({"contact_forces": {"f": np.ones((N, 3), complex)}}, r"contact_forces\['f'\] must be a real"),
    "extras-ragged": ({"extras": {"e": [[1], [1, 2]]}}, r"extras\['e'\] is not a rectangular array"),
    "extras-object": ({"extras": {"e": np.full(N, None)}}, r"extras\['e'\] must be a bool, numeric"),
    "trajectory-str": ({"trajectory": np.full(N, "a")}, r"'trajectory' must be an integer array .* dtype <U1"),
    "metadata-int": ({"metadata": 5}, r"field 'metadata' must be a mapping \(dict\), got int"),
}
"""Before: ValueError (ragged q / extras), TypeError (metadata, forces list); robot 3, complex forces (with a
ComplexWarning), object extras and zero-width q were accepted."""


@pytest.mark.parametrize("case", sorted(CTOR_CASES))
def test_construction_bad_arrays(case):
    change, message = CTOR_CASES[case]
    fields = {**_arrays(), "robot": "toy", **change}
    if case == "q-width-0":
        fields.update(v=np.zeros((N, 0)), a=np.zeros((N, 0)), tau=np.zeros((N, 0)))
    with pytest.raises(DatasetError, match=message):
        TrajectoryDataset(**fields)


def test_save_circular_metadata(tmp_path):
    meta: dict = {}
    meta["self"] = meta
    with pytest.raises(DatasetError, match="metadata is not JSON-serialisable: Circular reference"):
        TrajectoryDataset(**_arrays(), robot="toy", metadata=meta).save(tmp_path / "c.npz")
    assert not (tmp_path / "c.npz").exists()


# ---------------------------------------------------------------------- read_json
@pytest.mark.parametrize("content, expect, message", [
    (b"", None, r"truth file .*f\.json is empty"),
    (b" \n\t", None, r"is empty"),
    (b"\xff\xfe{}", None, r"cannot read truth file .*f\.json: not UTF-8 text \(byte 0"),
    (b"{oops", None, r"f\.json is not valid JSON"),
    (b"[" * 50_000 + b"]" * 50_000, None, r"f\.json is not valid JSON: nested too deeply"),
    (b"[1, 2]", dict, r"f\.json must hold a JSON object at its top level, got a JSON array"),
    (b"null", dict, r"got null"),
    (b"true", float, r"must hold a JSON number at its top level, got a JSON boolean"),
], ids=["empty", "blank", "not-utf8", "not-json", "deep", "list-for-dict", "null-for-dict", "bool-for-number"])
def test_read_json_bad_files(tmp_path, content, expect, message):
    path = tmp_path / "f.json"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=message):
        read_json(path, "truth file", expect=expect)


def test_read_json_directory_bom_and_valid(tmp_path):
    with pytest.raises(ConfigError, match=r"cannot read truth file .*: it is a directory"):
        read_json(tmp_path, "truth file")
    (tmp_path / "bom.json").write_bytes(b'\xef\xbb\xbf{"a": 1}')
    assert read_json(tmp_path / "bom.json", "x", expect=dict) == {"a": 1}
    (tmp_path / "n.json").write_text("3")
    assert read_json(tmp_path / "n.json", "x", expect=float) == 3
    assert read_json(tmp_path / "n.json", "x") == 3  # no expect: any JSON value, as before


# ---------------------------------------------------------------------- loaders: synthetic files in the real formats
def _panda_folder(root: Path, n: int = 80, seed: int = 0) -> Path:
    """A Gaz 2019 folder: one value per line, sample-major, 7 joints; time about 1 kHz, unevenly spaced."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    t = np.r_[0.0, np.cumsum(rng.uniform(0.7e-3, 1.3e-3, n - 1))]
    for name, x in (("time", t), ("positions", rng.normal(size=(n, 7))), ("velocity", rng.normal(size=(n, 7))),
                    ("torques", rng.normal(size=(n, 7)))):
        np.savetxt(root / f"exciting_traj_{name}.txt", x.reshape(-1), fmt="%.9g")
    np.savetxt(root / "gen_params.txt", 0.1 * rng.normal(size=(14, 5)), fmt="%.4f", delimiter="\t")
    np.savetxt(root / "gen_q0.txt", rng.normal(size=7), fmt="%.6f")
    np.savetxt(root / "gen_time.txt", np.arange(50) * 1e-3, fmt="%.4f")
    return root


def test_panda_synthetic_valid_matches_scipy(tmp_path):
    """The synthetic log loads; the velocity equals an independent interpolation + filtfilt (to 1e-12)."""
    from scipy.signal import butter, filtfilt

    folder = _panda_folder(tmp_path / "p")
    data = load_panda_gaz2019(folder)
    t_raw = np.loadtxt(folder / "exciting_traj_time.txt")
    v_raw = np.loadtxt(folder / "exciting_traj_velocity.txt").reshape(-1, 7)
    v = np.stack([np.interp(data.t, t_raw, v_raw[:, j]) for j in range(7)], axis=1)
    b, a = butter(4, 5.0 / 500.0)
    np.testing.assert_allclose(data.v, filtfilt(b, a, v, axis=0), atol=1e-12)


PANDA_CASES = {
    "dt-zero": ({"dt": 0.0}, None, r"dt must be a finite positive number, got 0\.0"),
    "dt-nan": ({"dt": float("nan")}, None, r"dt must be a finite positive number, got nan"),
    "dt-string": ({"dt": "1e-3"}, None, r"dt must be a finite positive number, got '1e-3'"),
    "dt-tiny": ({"dt": 1e-6, "cutoff_hz": 1e5}, None, r"more than 100x\): choose a larger dt"),
    "dt-huge": ({"dt": 1.0, "cutoff_hz": 0.1}, None, r"needs more than 15"),
    "order-zero": ({"filter_order": 0}, None, r"filter_order must be an integer from 1 to 20, got 0"),
    "order-float": ({"filter_order": 2.5}, None, r"filter_order must be an integer"),
    "order-unstable": ({"filter_order": 14}, None, r"numerically unstable"),
    "cutoff-above-nyquist": ({"cutoff_hz": 600.0}, None, r"cutoff_hz must be in \(0, 500\.0\)"),
    "time-empty": ({}, ("time", ""), r"exciting_traj_time\.txt is empty: no numeric values"),
    "time-one-row": ({}, ("time", "0.0\n"), r"exciting_traj_time\.txt has 1 sample"),
    "torques-empty": ({}, ("torques", ""), r"exciting_traj_torques\.txt is empty"),
    "positions-nan": ({}, ("positions", "nan\n" * 7 * 80), r"exciting_traj_positions\.txt has a non-finite value"),
    "time-inf": ({}, ("time", "0\ninf\n"), r"exciting_traj_time\.txt has a non-finite value at data row 1"),
    "time-decreasing": ({}, ("time", "".join(f"{x}\n" for x in np.arange(80)[::-1] * 1e-3)),
                        r"exciting_traj_time\.txt is not strictly increasing \(sample 1\)"),
    "time-short": ({}, ("time", "".join(f"{x}\n" for x in np.arange(80) * 1e-3)[: 40 * 6]),
                   r"exciting_traj_positions\.txt has 80 samples, time has"),
    "velocity-not-7": ({}, ("velocity", "1\n" * 15), r"exciting_traj_velocity\.txt has 15 values, not a multiple of 7"),
    "torques-text": ({}, ("torques", "torque\n"), r"exciting_traj_torques\.txt is not a numeric text file"),
    "torques-not-utf8": ({}, ("torques", b"\xff\xfe"), r"exciting_traj_torques\.txt is not a numeric text file"),
    "positions-missing": ({}, ("positions", None), r"Panda Gaz 2019 file not found: .*exciting_traj_positions"),
}
"""Before: ZeroDivisionError (dt 0), TypeError (dt string), IndexError / UserWarning (empty time), scipy
ValueError (short log, one row, float or zero order), MemoryError (tiny dt); NaN time was reported as a NaN
position without the file name; an unstable order-14 filter returned NaN."""


@pytest.mark.parametrize("case", sorted(PANDA_CASES))
def test_panda_bad_inputs(tmp_path, case):
    kwargs, edit, message = PANDA_CASES[case]
    folder = _panda_folder(tmp_path / "p")
    if edit is not None:
        path = folder / f"exciting_traj_{edit[0]}.txt"
        if edit[1] is None:
            path.unlink()
        else:
            path.write_bytes(edit[1] if isinstance(edit[1], bytes) else edit[1].encode())
    with pytest.raises(DatasetError, match=message) as info:
        load_panda_gaz2019(folder, **kwargs)
    if edit is not None:
        assert str(folder) in str(info.value)


def test_panda_reference_and_delay_bad_inputs(tmp_path):
    folder = _panda_folder(tmp_path / "p")
    (folder / "gen_time.txt").write_text("")
    with pytest.raises(DatasetError, match=r"gen_time\.txt is empty"):
        panda_gaz2019_reference(folder)
    (folder / "gen_q0.txt").write_text("nan\n" * 7)
    with pytest.raises(DatasetError, match=r"gen_q0\.txt has a non-finite value"):
        panda_gaz2019_reference(folder, np.zeros(3))
    with pytest.raises(DatasetError, match=r"t must be a 1-D array of finite times"):
        panda_gaz2019_reference(folder, np.zeros((2, 2)))
    with pytest.raises(DatasetError, match=r"delay must be a finite number"):
        panda_gaz2019_reference(folder, np.zeros(3), delay=float("inf"))
    with pytest.raises(DatasetError, match=r"bounds must be two finite delays low < high"):
        fit_panda_gaz2019_delay(folder, bounds=(0.1, 0.0))
    (folder / "exciting_traj_positions.txt").write_text("0\n" * 70)
    with pytest.raises(DatasetError, match=r"exciting_traj_positions\.txt has 10 samples, time has 80"):
        fit_panda_gaz2019_delay(folder)


def _sarcos(path: Path, x) -> Path:
    savemat(str(path), {"sarcos_inv_test": x})
    return path


def test_sarcos_bad_inputs(tmp_path):
    rng = np.random.default_rng(0)
    good = _sarcos(tmp_path / "ok.mat", rng.normal(size=(6, 28)))
    assert len(load_sarcos(good)) == 6 and len(load_sarcos(_sarcos(tmp_path / "one.mat", rng.normal(size=(1, 28))))) == 1
    for dt, shown in ((0.0, "0.0"), (-0.01, "-0.01"), (float("inf"), "inf"), ("x", "'x'")):
        with pytest.raises(DatasetError, match=rf"dt must be a finite positive number, got {re.escape(shown)}"):
            load_sarcos(good, dt=dt)
    raw = good.read_bytes()
    cases = {
        "zero.mat": (b"", r"zero\.mat is empty \(0 bytes\)"),
        "trunc.mat": (raw[: len(raw) // 2], r"trunc\.mat: data element at byte 128 claims \d+ bytes beyond its end"),
        "rand.mat": (rng.bytes(300), r"rand\.mat is not a MATLAB v5 file \(no 128-byte v5 header"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(DatasetError, match=message):
            load_sarcos(tmp_path / name)
    x = rng.normal(size=(6, 28))
    x[2, 9] = np.nan
    for name, value, message in (
        ("nan.mat", x, r"nan\.mat: field v has a non-finite value at sample 2"),
        ("empty.mat", np.zeros((0, 28)), r"empty\.mat: the SARCOS matrix has no samples"),
        ("cell.mat", np.array([[1, "a"]], dtype=object), r"cell\.mat: variable at byte 128 is not a numeric matrix"),
        ("text.mat", "hello", r"text\.mat: variable at byte 128 is not a numeric matrix \(MATLAB class 4\)"),
        ("complex.mat", np.ones((4, 28)) * 1j, r"complex\.mat: .* got complex128"),
        ("narrow.mat", np.ones((4, 27)), r"narrow\.mat: expected an \(N, 28\) array, got \(4, 27\)"),
    ):
        with pytest.raises(DatasetError, match=message):
            load_sarcos(_sarcos(tmp_path / name, value))
    with pytest.raises(DatasetError, match=r"SARCOS file not found"):
        load_sarcos(tmp_path / "none.mat")
    # miDOUBLE (9) -> 137 in the real part's tag: scipy 1.17's loadmat dies of SIGSEGV on it (checked in a
    # child process while writing this test); the tag walk refuses it first
    k = raw.index(struct.pack("<II", 9, 6 * 28 * 8))
    (tmp_path / "segv.mat").write_bytes(raw[:k] + bytes([raw[k] | 0x80]) + raw[k + 1:])
    with pytest.raises(DatasetError, match=rf"segv\.mat: unknown MAT data type 137 at byte {k} \(in the variable at byte 128\)"):
        load_sarcos(tmp_path / "segv.mat")


def _delan_arrays(n: int = 10, **change) -> dict:
    rng = np.random.default_rng(0)
    d = dict(t=np.arange(n) * 0.04, qp=rng.normal(size=(n, 2)), qv=rng.normal(size=(n, 2)),
             qa=rng.normal(size=(n, 2)), tau=rng.normal(size=(n, 2)), m=rng.normal(size=(n, 2)),
             c=rng.normal(size=(n, 2)), g=rng.normal(size=(n, 2)), mass_matrix=rng.normal(size=(n, 2, 2)),
             trajectory_index=np.r_[np.zeros(n // 2, int), np.ones(n - n // 2, int)], labels=np.array(["a", "b"]))
    d.update(change)
    return d


@pytest.mark.parametrize("change, message", [
    ({"trajectory_index": np.full(10, np.nan)}, r"'trajectory_index' must be a 1-D integer array, got dtype float64"),
    ({"trajectory_index": np.full(10, 5)}, r"'trajectory_index' must index 'labels' \(0 to 1\), got values 5 to 5"),
    ({"labels": np.array("ab")}, r"'labels' must be a non-empty 1-D text array"),
    ({"m": np.full((10, 2), "x")}, r"'m' must be a real numeric array, got dtype <U1"),
    ({"g": np.zeros((10, 3))}, r"'g' must have the shape of 'tau' \(10, 2\), got \(10, 3\)"),
    ({"mass_matrix": np.zeros((3, 2, 2))}, r"'mass_matrix' must have shape \(N, n, n\)"),
    ({"qa": np.full((10, 2), np.inf)}, r"field a has a non-finite value at sample 0"),
    ({"t": np.zeros(10)}, r"field 't' is not strictly increasing"),
])
def test_delan_bad_arrays(tmp_path, change, message):
    _npz(tmp_path / "character_data.npz", **_delan_arrays(**change))
    with pytest.raises(DatasetError, match=r"character_data\.npz: " + message):
        load_delan_character(tmp_path)


def test_delan_bad_files(tmp_path):
    path = tmp_path / "character_data.npz"
    valid = _npz(path, **_delan_arrays()).read_bytes()
    assert len(load_delan_character(path)) == 10
    for content, message in ((b"", r"is empty \(0 bytes\)"), (valid[:300], r"is truncated or corrupted: BadZipFile")):
        path.write_bytes(content)
        with pytest.raises(DatasetError, match=r"DeLaN character data file .*character_data\.npz " + message):
            load_delan_character(path)
    np.savez(path, labels=np.array([{}], dtype=object))
    with pytest.raises(DatasetError, match=r"character_data\.npz holds an object array, which would need unpickling"):
        load_delan_character(path)


# ---------------------------------------------------------------------- hypothesis fuzz
_DTYPES = st.sampled_from(["f8", "f4", "i8", "u1", "?", "c16", "U2", "O"])


@st.composite
def _field(draw, n: int, width: int | None):
    """An array meant for one field: usually the right shape and dtype, sometimes not, sometimes with NaN."""
    rows = draw(st.sampled_from([n, n, n, 0, 1, n + 1]))
    shape = (rows,) if width is None else (rows, draw(st.sampled_from([width, width, width, 0, width + 1])))
    if draw(st.integers(0, 9)) == 0:
        shape = shape + (2,)
    dtype = draw(st.sampled_from(["f8"] * 6 + ["i8", "?", "c16", "U2", "O"]))
    x = np.arange(int(np.prod(shape)), dtype=float).reshape(shape) * 0.01
    if dtype == "O":
        x = x.astype(object)
        if x.size:
            x.flat[0] = draw(st.sampled_from([None, "a", [1, 2], 1.5]))
        return x
    x = x.astype(dtype)
    if dtype == "f8" and x.size and draw(st.integers(0, 5)) == 0:
        x.flat[draw(st.integers(0, x.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return x


@fuzz(1500)
@given(st.data())
def test_fuzz_construction_only_our_errors(data):
    """Random (often wrong) fields: either a DatasetError or a data set whose invariants hold when re-checked."""
    n = data.draw(st.integers(1, 6))
    fields = {"t": data.draw(_field(n, None)), "robot": data.draw(st.sampled_from(["toy", "", 3, None]))}
    for name in ("q", "v", "a", "tau"):
        fields[name] = data.draw(_field(n, 2))
    if data.draw(st.booleans()):
        fields["trajectory"] = data.draw(st.sampled_from([np.zeros(n, int), np.zeros(n), np.arange(n), [0] * n,
                                                          np.zeros(n + 1, int), "abc"]))
    if data.draw(st.booleans()):
        fields["contact_forces"] = data.draw(st.sampled_from([{"f": data.draw(_field(n, 3))}, [1], None]))
    if data.draw(st.booleans()):
        fields["extras"] = {"e": data.draw(_field(n, 2))}
    if data.draw(st.booleans()):
        fields["metadata"] = data.draw(st.sampled_from([{"a": 1}, [1, 2], 5, None]))
    try:
        d = TrajectoryDataset(**fields)
    except HybridFelanError:
        return
    # independent re-check of what a constructed data set promises
    assert isinstance(d.robot, str) and d.robot
    for name in ("q", "v", "a", "tau"):
        arr = getattr(d, name)
        assert arr.dtype == np.float64 and arr.shape[0] == len(d) and arr.shape[1] > 0 and np.isfinite(arr).all()
    assert np.isfinite(d.t).all()
    same = d.trajectory[1:] == d.trajectory[:-1]
    assert (np.diff(d.t)[same] > 0).all()
    assert all(x.dtype.kind in "biufUS" for x in d.extras.values())


@dataclass(frozen=True, repr=False)  # repr=False: hypothesis prints fixtures, keep it short
class _Saved:
    original: TrajectoryDataset
    raw: bytes
    folder: Path


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> _Saved:
    folder = tmp_path_factory.mktemp("fuzz_npz")
    d = _dataset(8)
    return _Saved(d, d.save(folder / "valid.npz").read_bytes(), folder)


@fuzz(1500)
@given(data=st.data())
def test_fuzz_single_bit_flip_fails_or_loads_the_original(saved, data):
    """A single flipped bit anywhere in a saved data set: a DatasetError, or (a bit of the zip's unchecked
    bookkeeping: timestamps, attributes) the original data set bit for bit. Measured: ~90 % raise."""
    original, raw, folder = saved.original, saved.raw, saved.folder
    k = data.draw(st.integers(0, len(raw) - 1))
    bit = data.draw(st.integers(0, 7))
    path = folder / "flip.npz"
    path.write_bytes(raw[:k] + bytes([raw[k] ^ (1 << bit)]) + raw[k + 1:])
    try:
        loaded = TrajectoryDataset.load(path)
    except HybridFelanError:
        return
    assert loaded.equals(original), f"byte {k} bit {bit} changed the data silently"


@fuzz(1000)
@given(data=st.data())
def test_fuzz_corrupted_bytes_only_our_errors(saved, data):
    """Truncations, inserted and overwritten byte runs, several flips: only HybridFelanError (or success)."""
    raw, folder = saved.raw, saved.folder
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 3))):
        op = data.draw(st.sampled_from(["truncate", "insert", "overwrite", "flip", "delete"]))
        k = data.draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "truncate":
            b = b[:k]
        elif op == "insert":
            b[k:k] = data.draw(st.binary(min_size=1, max_size=16))
        elif op == "overwrite":
            run = data.draw(st.binary(min_size=1, max_size=16))
            b[k:k + len(run)] = run
        elif op == "delete":
            del b[k:k + data.draw(st.integers(1, 16))]
        elif b:
            b[k] ^= 1 << data.draw(st.integers(0, 7))
    path = folder / "corrupt.npz"
    path.write_bytes(bytes(b))
    try:
        TrajectoryDataset.load(path)
    except HybridFelanError:
        pass


_TEXT_TOKENS = st.sampled_from(["0", "1e-3", "-2.5", "nan", "inf", "", " ", "\n", "\t", "#", "x", ",", "1e999",
                                "0.001", "\r\n", "\x00", "\xff"])


@pytest.fixture(scope="module")
def panda_dir(tmp_path_factory) -> Path:
    return _panda_folder(tmp_path_factory.mktemp("fuzz_panda") / "p", n=40)


@fuzz(400)
@given(data=st.data())
def test_fuzz_panda_loader_only_our_errors(panda_dir, data):
    """One fuzzed file of a small Gaz 2019 folder plus fuzzed dt / cutoff / order: only HybridFelanError."""
    name = data.draw(st.sampled_from(["time", "positions", "velocity", "torques"]))
    path = panda_dir / f"exciting_traj_{name}.txt"
    original = path.read_bytes()
    lines = original.decode().splitlines(keepends=True)
    mode = data.draw(st.sampled_from(["tokens", "bytes", "truncate", "edit"]))
    if mode == "tokens":
        content = "".join(data.draw(st.lists(_TEXT_TOKENS, max_size=60))).encode("utf-8", "surrogatepass")
    elif mode == "bytes":
        content = data.draw(st.binary(max_size=200))
    elif mode == "truncate":
        content = original[: data.draw(st.integers(0, len(original)))]
    else:
        i = data.draw(st.integers(0, len(lines) - 1))
        lines[i] = data.draw(_TEXT_TOKENS) + "\n"
        content = "".join(lines).encode("utf-8", "surrogatepass")
    kwargs = {}
    if data.draw(st.booleans()):
        kwargs["dt"] = data.draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2, 2),
                                           st.sampled_from([1e-3, 2e-3, 1e-300, "1"])))
    if data.draw(st.booleans()):
        kwargs["cutoff_hz"] = data.draw(st.one_of(st.floats(), st.sampled_from([5.0, 499.0, 1e-12])))
    if data.draw(st.booleans()):
        kwargs["filter_order"] = data.draw(st.one_of(st.integers(-3, 40), st.sampled_from([2.0, True, 10 ** 9])))
    try:
        path.write_bytes(content)
        load_panda_gaz2019(panda_dir, **kwargs)
    except HybridFelanError:
        pass
    finally:
        path.write_bytes(original)


@pytest.fixture(scope="module")
def sarcos_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz_sarcos")
    _sarcos(folder / "ok.mat", np.random.default_rng(0).normal(size=(5, 28)))
    return folder


@fuzz(500)
@given(data=st.data())
def test_fuzz_sarcos_loader_only_our_errors(sarcos_dir, data):
    """A small SARCOS .mat with flipped, overwritten or cut bytes: only HybridFelanError (or success)."""
    folder = sarcos_dir
    b = bytearray((folder / "ok.mat").read_bytes())
    k = data.draw(st.integers(0, len(b) - 1))
    op = data.draw(st.sampled_from(["flip", "overwrite", "truncate"]))
    if op == "flip":
        b[k] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "overwrite":
        run = data.draw(st.binary(min_size=1, max_size=8))
        b[k:k + len(run)] = run
    else:
        b = b[:k]
    path = folder / "fuzz.mat"
    path.write_bytes(bytes(b))
    try:
        load_sarcos(path, dt=data.draw(st.sampled_from([0.01, 0.0, -1.0, float("nan")])))
    except HybridFelanError:
        pass


@pytest.fixture(scope="module")
def delan_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz_delan")
    _npz(folder / "valid.npz", **_delan_arrays())
    return folder


def _replacements(ref: np.ndarray) -> list[np.ndarray]:
    """Wrong versions of one array: cut, complex, text, flattened, empty, NaN, an extra axis, object."""
    out = [ref[:3], ref.astype(str), ref.reshape(-1), np.zeros(0), ref[..., None], np.array([None] * 3, dtype=object)]
    if ref.dtype.kind in "fiu":
        out += [ref.astype(complex), np.full(ref.shape, np.nan), -ref - 1]
    return out


@fuzz(500)
@given(data=st.data())
def test_fuzz_delan_loader_only_our_errors(delan_dir, data):
    """The DeLaN character npz with corrupted bytes or a replaced array: only HybridFelanError (or success)."""
    path = delan_dir / "fuzz.npz"
    if data.draw(st.booleans()):
        b = bytearray((delan_dir / "valid.npz").read_bytes())
        k = data.draw(st.integers(0, len(b) - 1))
        run = data.draw(st.binary(min_size=0, max_size=8))
        b[k:k + data.draw(st.integers(0, 8))] = run
        path.write_bytes(bytes(b))
    else:
        arrays = _delan_arrays()
        key = data.draw(st.sampled_from(sorted(arrays)))
        arrays[key] = data.draw(st.sampled_from(_replacements(arrays[key])))
        if arrays[key].dtype == object:
            np.savez(path, **arrays)
        else:
            _npz(path, **arrays)
    try:
        load_delan_character(path)
    except HybridFelanError:
        pass


@fuzz(300)
@given(content=st.one_of(st.binary(max_size=64), st.text(max_size=64).map(lambda s: s.encode("utf-8", "replace"))),
       expect=st.sampled_from([None, dict, list, float]))
def test_fuzz_read_json_only_config_errors(tmp_path, content, expect):
    """Arbitrary bytes as a JSON side file: a ConfigError, or a value of the expected type."""
    path = tmp_path / "side.json"
    path.write_bytes(content)
    try:
        value = read_json(path, "side file", expect=expect)
    except ConfigError:
        return
    assert expect is None or isinstance(value, expect) or (expect is float and type(value) is int)
