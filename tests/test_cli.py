"""The command line: round trips through `python -m jaxgws`, bad files, interrupted runs.

Subprocesses cost a JAX import and a compilation each, so only the round trips use them; error
handling and resuming call :func:`jaxgws.cli.main` in this process.
"""

import importlib
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import jaxgws.cli.score as cli_score
import jaxgws.io as grasp_files
from jaxgws import cli
from jaxgws.geometry.mesh import load_mesh
from jaxgws.geometry.sampling import sample_grasps

ROOT = pathlib.Path(__file__).resolve().parents[1]
MU = 0.3


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    """One persistent XLA cache for this module's runs (not the user's ~/.cache)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXGWS_CACHE_DIR", str(tmp_path_factory.mktemp("xla")))
        yield


def _run(*args, cwd):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.run(
        [sys.executable, "-m", "jaxgws", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def banana():
    return load_mesh("011_banana")


@pytest.fixture(scope="module")
def grasps(banana):
    return sample_grasps(banana, 3, 24, method="antipodal", seed=5)


@pytest.fixture(scope="module")
def expected(banana, grasps):
    from jaxgws.solver import quality

    r = quality(grasps.contacts, grasps.normals, banana.com, mu=MU)
    return np.asarray(r.q), np.asarray(r.force_closure)


def _check_close(q, fc, expected):
    # Same solver, other batch sizes/padding/compilation: equal to the solver's accuracy.
    np.testing.assert_allclose(q, expected[0], rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(fc, expected[1])


def test_sample_then_score_npz(tmp_path, banana, grasps, expected):
    run = _run("sample", "--mesh", "011_banana", "--contacts", 3, "--count", 24,
               "--method", "antipodal", "--seed", 5, "-o", "g.npz", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    with np.load(tmp_path / "g.npz") as d:
        assert d["contacts"].shape == (24, 3, 3) and d["normals"].shape == (24, 3, 3)
        np.testing.assert_allclose(d["com"], banana.com)
        assert float(d["mu"]) == MU
        np.testing.assert_array_equal(d["contacts"], grasps.contacts)  # same seed, same grasps
    run = _run("score", "g.npz", "--chunk", 12, "-o", "r.npz", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "scored 24 grasps" in run.stderr
    assert "CPU device" in run.stderr
    assert not (tmp_path / "r.npz.partial").exists()
    with np.load(tmp_path / "r.npz") as d:
        _check_close(d["q"], d["force_closure"], expected)


def test_score_csv_round_trip(tmp_path, banana, grasps, expected):
    grasp_files.write_grasps(
        str(tmp_path / "g.csv"), grasps.contacts, grasps.normals, banana.com, MU
    )
    header = (tmp_path / "g.csv").read_text().splitlines()[0]
    assert header.startswith("p0x,p0y,p0z,n0x,n0y,n0z,p1x")
    run = _run("score", "g.csv", "--mesh", "011_banana", "--mu", MU, "--chunk", 12, "-o", "r.csv",
               "--cpu-devices", 2, cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "on 2 CPU devices" in run.stderr  # each chunk split over two concurrent devices
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0] == "index,q,force_closure" and len(lines) == 25
    table = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    np.testing.assert_array_equal(table[:, 0], np.arange(24))
    _check_close(table[:, 1], table[:, 2].astype(bool), expected)


def test_demo_writes_png(tmp_path):
    run = _run("demo", "--count", 12, "-o", "demo.png", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "grasps/s" in run.stdout and "force closure" in run.stdout
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_after_interruption(tmp_path, banana, grasps, expected, capsys):
    src = tmp_path / "g.npz"
    np.savez(src, contacts=grasps.contacts, normals=grasps.normals, com=banana.com, mu=MU)
    out = tmp_path / "r.npz"
    args = ["score", str(src), "--chunk", "12", "-o", str(out), "--quiet"]
    assert cli.main(args + ["--stop-after-chunks", "1"]) == 3
    partial = tmp_path / "r.npz.partial"
    assert sorted(p.name for p in partial.iterdir()) == ["chunk_000000.npz", "manifest.json"]
    assert not out.exists()

    assert cli.main(args) == 2  # refuses to overwrite an unfinished run without --resume
    assert "--resume" in capsys.readouterr().err
    assert cli.main(args + ["--resume", "--chunk", "8"]) == 2
    assert "chunk" in capsys.readouterr().err  # other chunking than the run being resumed

    timings = tmp_path / "t.json"
    assert cli.main(args + ["--resume", "--timings-json", str(timings)]) == 0
    assert json.loads(timings.read_text())["computed_chunks"] == 1  # chunk 0 was kept
    assert not partial.exists()
    with np.load(out) as d:
        _check_close(d["q"], d["force_closure"], expected)


def _error(capsys, *args):
    code = cli.main(["score", *map(str, args)])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    return err


def test_bad_files_give_clear_messages(tmp_path, grasps, capsys):
    out = tmp_path / "r.npz"
    csv = tmp_path / "g.csv"
    grasp_files.write_grasps(str(csv), grasps.contacts[:3], grasps.normals[:3], np.zeros(3), MU)
    lines = csv.read_text().splitlines()

    bad = tmp_path / "bad_value.csv"
    fields = lines[2].split(",")
    fields[4] = "abc"
    bad.write_text("\n".join([lines[0], lines[1], ",".join(fields)]) + "\n")
    err = _error(capsys, bad, "--com", 0, 0, 0, "-o", out)
    assert "bad_value.csv: line 3, column 'n0y'" in err and "'abc'" in err

    short = tmp_path / "short.csv"
    short.write_text("\n".join([lines[0], lines[1], ",".join(fields[:-1])]) + "\n")
    err = _error(capsys, short, "--com", 0, 0, 0, "-o", out)
    assert "short.csv: line 3: expected 18 fields, got 17" in err

    header = tmp_path / "header.csv"
    header.write_text("p0x,p0y,p0z,n0x,n0y,nz\n1,2,3,4,5,6\n")
    err = _error(capsys, header, "--com", 0, 0, 0, "-o", out)
    assert "header.csv" in err and "unknown column 'nz'" in err

    zero = tmp_path / "zero.npz"
    normals = grasps.normals.copy()
    normals[4, 1] = 0.0
    np.savez(zero, contacts=grasps.contacts, normals=normals)
    err = _error(capsys, zero, "--com", 0, 0, 0, "-o", out)
    assert "zero.npz: grasp 4: the normal of contact 1 has zero length" in err

    nan = tmp_path / "nan.csv"
    fields = lines[2].split(",")
    fields[0] = "nan"
    nan.write_text("\n".join([lines[0], lines[1], ",".join(fields)]) + "\n")
    err = _error(capsys, nan, "--com", 0, 0, 0, "-o", out)
    assert "nan.csv: line 3 (grasp 1): contacts contain NaN" in err

    no_com = tmp_path / "nocom.npz"
    np.savez(no_com, contacts=grasps.contacts, normals=grasps.normals)
    assert "--mesh or --com" in _error(capsys, no_com, "-o", out)

    missing = tmp_path / "missing.npz"
    np.savez(missing, contacts=grasps.contacts)
    assert "missing.npz: missing array(s) normals" in _error(capsys, missing, "-o", out)

    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.zeros((4, 3, 5)))
    assert "wrong.npy: expected an array of shape (k, n, 6)" in _error(capsys, wrong, "-o", out)

    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    assert "junk.npz: not an .npz file" in _error(capsys, junk, "--com", 0, 0, 0, "-o", out)

    assert "nothere.csv: no such file" in _error(capsys, tmp_path / "nothere.csv", "-o", out)
    assert "must end in one of" in _error(capsys, csv, "--com", 0, 0, 0, "-o", tmp_path / "r.txt")
    assert "unknown bundled object" in _error(capsys, csv, "--mesh", "banana", "-o", out)
    assert not out.exists()


def test_npy_layouts_read_the_same(tmp_path, grasps):
    flat = tmp_path / "flat.npy"
    np.save(flat, np.concatenate([grasps.contacts, grasps.normals], axis=-1))
    rec = tmp_path / "rec.npy"
    dtype = np.dtype([("contacts", "f8", (3, 3)), ("normals", "f8", (3, 3))])
    table = np.zeros(len(grasps.contacts), dtype=dtype)
    table["contacts"], table["normals"] = grasps.contacts, grasps.normals
    np.save(rec, table)
    for path in (flat, rec):
        g = grasp_files.read_grasps(str(path))
        np.testing.assert_array_equal(g.contacts, grasps.contacts)
        np.testing.assert_array_equal(g.normals, grasps.normals)


def test_help_lists_commands(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    for name in ("demo", "score", "sample"):
        assert name in text
    assert "p0x,p0y,p0z,n0x,n0y,n0z" in text
    assert cli.main([]) == 2


def test_the_command_line_imports_no_mesh_or_plot_library():
    # Every `jaxgws score` pays for what `import jaxgws.cli` loads: trimesh with scipy is about
    # 0.5 s, and a file with a centre of mass needs neither (nor matplotlib).
    code = (
        "import sys, jaxgws, jaxgws.cli\n"
        "print(sorted({'trimesh', 'scipy', 'matplotlib'} & {m.split('.')[0] for m in sys.modules}))"
    )
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    )
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "[]"


def test_grasp_file_errors_are_value_errors_naming_the_line(tmp_path):
    bad = tmp_path / "g.csv"
    bad.write_text("# two contacts\np0x,p0y\n1,2\n")
    with pytest.raises(ValueError, match=r"g\.csv: line 2: the header lacks column p0z"):
        grasp_files.read_grasps(str(bad))
    with pytest.raises(grasp_files.GraspFileError, match="no such file"):
        grasp_files.read_grasps(str(tmp_path / "missing.npz"))


def _one_line_error(capsys, argv):
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_user_errors_stop_before_any_work(tmp_path, banana, grasps, capsys, monkeypatch):
    src = tmp_path / "g.npz"
    np.savez(src, contacts=grasps.contacts, normals=grasps.normals, com=banana.com, mu=MU)
    (tmp_path / "taken.npz").mkdir()
    (tmp_path / "plain").write_text("a file, not a folder")
    ro = tmp_path / "ro.npz"
    ro.write_text("old results")
    ro.chmod(0o444)
    before = sorted(p.name for p in tmp_path.iterdir())

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the options were checked")

    monkeypatch.setattr(cli_score, "read_grasps", no_work)
    monkeypatch.setattr("jaxgws.geometry.mesh.load_mesh", no_work)
    score = ["score", src, "--quiet"]
    r = tmp_path / "r.npz"
    cases = [
        ("taken.npz: the output is a folder", [*score, "-o", tmp_path / "taken.npz"]),
        ("does not exist", [*score, "-o", tmp_path / "missing" / "r.npz"]),
        ("is not a folder", [*score, "-o", tmp_path / "plain" / "r.npz"]),
        ("exists and is read-only", [*score, "-o", ro]),
        ("the folder of --timings-json", [*score, "-o", r, "--timings-json", tmp_path / "no" / "t"]),
        ("--timings-json is a folder", [*score, "-o", r, "--timings-json", tmp_path]),
        ("--com must be a finite number, got nan", [*score, "-o", r, "--com", "nan", 0, 0]),
        ("--mu must be a finite number", [*score, "-o", r, "--mu", "inf"]),
        ("--torsion is for soft fingers", [*score, "-o", r, "--torsion", 0.01]),
        ("needs --torsion", [*score, "-o", r, "--contact-model", "soft"]),
        ("--torsion must be >= 0", [*score, "-o", r, "--contact-model", "soft", "--torsion", -1]),
        ("--method qhull scores hard fingers only",
         [*score, "-o", r, "--method", "qhull", "--contact-model", "soft", "--torsion", 0.01]),
        ("--torque-scale must be a finite number", [*score, "-o", r, "--torque-scale", "inf"]),
        # A dataset run (two inputs) shares the one-file run's checks of --com/--mesh/--torque-scale.
        ("--torque-scale mesh needs --mesh",
         ["score", src, src, "-o", tmp_path / "d", "--torque-scale", "mesh"]),
        ("--com must be a finite number",
         ["score", src, src, "-o", tmp_path / "d", "--com", 0, "inf", 0]),
        ("taken.npz: the output is a folder",
         ["sample", "--mesh", "011_banana", "-o", tmp_path / "taken.npz"]),
        ("--mu must be a finite number", ["sample", "--mesh", "011_banana", "--mu", "nan", "-o", r]),
        ("needs --torsion", ["synth", "--mesh", "011_banana", "--contact-model", "soft", "-o", r]),
        ("--lr must be > 0", ["synth", "--mesh", "011_banana", "--lr", 0, "-o", r]),
        ("taken.npz: the output is a folder",
         ["synth", "--mesh", "011_banana", "-o", tmp_path / "taken.npz"]),
    ]  # fmt: skip
    if os.geteuid() != 0:  # root writes into read-only folders
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o555)
        cases.append(("cannot write the output", [*score, "-o", locked / "r.npz"]))
    for message, argv in cases:
        assert message in _one_line_error(capsys, argv)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "locked") == before
    assert ro.read_text() == "old results"


def test_interrupted_first_chunk_leaves_nothing_that_blocks_a_rerun(
    tmp_path, banana, grasps, monkeypatch
):
    src = tmp_path / "g.npz"
    np.savez(src, contacts=grasps.contacts, normals=grasps.normals, com=banana.com, mu=MU)
    out = tmp_path / "r.npz"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    def stand_in(contacts, *args, **kwargs):  # the solver is not what this test is about
        return np.full(len(contacts), 0.5), np.ones(len(contacts), bool)

    monkeypatch.setattr(cli_score, "make_scorer", lambda *a: interrupted)
    assert cli.main(["score", str(src), "-o", str(out), "--quiet"]) == 130
    assert not (tmp_path / "r.npz.partial").exists()  # no chunk finished: nothing to resume
    monkeypatch.setattr(cli_score, "make_scorer", lambda *a: stand_in)
    assert cli.main(["score", str(src), "-o", str(out), "--quiet"]) == 0
    assert out.exists() and not (tmp_path / "r.npz.partial").exists()


def test_damaged_chunks_are_recomputed(tmp_path, banana, grasps, expected):
    src = tmp_path / "g.npz"
    np.savez(src, contacts=grasps.contacts, normals=grasps.normals, com=banana.com, mu=MU)
    out = tmp_path / "r.npz"
    args = ["score", str(src), "--chunk", "12", "-o", str(out), "--quiet"]
    assert cli.main(args + ["--stop-after-chunks", "1"]) == 3
    partial = tmp_path / "r.npz.partial"
    first, second = partial / "chunk_000000.npz", partial / "chunk_000001.npz"
    # Chunk 1: a valid chunk of this run, but of another position.
    second.write_bytes(first.read_bytes())
    # Chunk 0: a valid file whose values were changed (its checksum no longer matches).
    with np.load(first) as d:
        kept = {k: d[k] for k in d.files}
    kept["q"] = kept["q"] + 1.0
    np.savez(first, **kept)
    timings = tmp_path / "t.json"
    assert cli.main(args + ["--resume", "--timings-json", str(timings)]) == 0
    assert json.loads(timings.read_text())["computed_chunks"] == 2  # neither was trusted
    with np.load(out) as d:
        _check_close(d["q"], d["force_closure"], expected)


def test_score_soft_fingers(tmp_path, banana, grasps, monkeypatch):
    """--contact-model/--torsion reach the solver and the output (the soft solver: test_quality)."""
    solver = importlib.import_module("jaxgws.solver")
    seen = {}

    def recording(contacts, normals, com, **kwargs):
        seen.update(kwargs)
        k = len(contacts)
        return solver.QualityResult(np.full(k, 0.25), np.zeros((k, 6)), np.ones(k, bool))

    monkeypatch.setattr(solver, "quality", recording)
    src = tmp_path / "g.npz"
    np.savez(src, contacts=grasps.contacts, normals=grasps.normals, com=banana.com, mu=MU)
    out = tmp_path / "r.npz"
    argv = ["score", str(src), "-o", str(out), "--quiet", "--contact-model", "soft"]
    assert cli.main(argv + ["--torsion", "0.01"]) == 0
    assert seen["contact_model"] == "soft" and seen["torsion"] == 0.01
    with np.load(out) as d:
        assert str(d["contact_model"]) == "soft" and float(d["torsion"]) == 0.01
        np.testing.assert_array_equal(d["q"], 0.25)
