"""Dataset scoring: many files into one Parquet folder, in this process and on a local Ray cluster.

The reference is the single-process ``jaxgws score`` of each file. Inputs are small (three files,
blocks of 8 rows) so that the cost is the Ray cluster (one per module) and its actors' start-up.
"""

import json
import os
import signal

import numpy as np
import pytest

pytest.importorskip("pyarrow")

from jaxgws import cli, dataset  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.io import write_grasps  # noqa: E402

BLOCK = 8
MU = 0.3


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    """Workers share this module's persistent XLA cache (not the user's ~/.cache)."""
    import jax

    if not jax.config.jax_compilation_cache_dir:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("JAXGWS_CACHE_DIR", str(tmp_path_factory.mktemp("xla")))
            yield
    else:
        yield


@pytest.fixture(scope="module")
def banana():
    return load_mesh("011_banana")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, banana):
    """Three grasp files (.npz 20 rows, .csv 12, .parquet 12) of 3-contact antipodal grasps."""
    folder = tmp_path_factory.mktemp("grasps")
    paths = []
    for i, (ext, k) in enumerate((("npz", 20), ("csv", 12), ("parquet", 12))):
        g = sample_grasps(banana, 3, k, method="antipodal", seed=40 + i)
        path = str(folder / f"g{i}.{ext}")
        write_grasps(path, g.contacts, g.normals, banana.com, MU)
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def single(inputs, banana, tmp_path_factory):
    """``jaxgws score FILE --chunk 8`` of each file: ``{path: (q, force_closure)}``."""
    out = tmp_path_factory.mktemp("single")
    com = [str(c) for c in banana.com]
    result = {}
    for i, path in enumerate(inputs):
        target = str(out / f"r{i}.npz")
        args = ["score", path, "--com", *com, "--chunk", str(BLOCK), "-o", target, "--quiet"]
        assert cli.main(args) == 0
        with np.load(target) as d:
            result[path] = (d["q"], d["force_closure"])
    return result


def _check_against(table, single, paths):
    """Every row of every file exactly once, with the single-process Q and force closure."""
    files = np.asarray(table.column("file").to_pylist())
    rows = table.column("row").to_numpy()
    q = table.column("q").to_numpy()
    fc = table.column("force_closure").to_numpy()
    assert sorted(set(files)) == sorted(paths)
    for path in paths:
        mine = files == path
        ref_q, ref_fc = single[path]
        np.testing.assert_array_equal(np.sort(rows[mine]), np.arange(len(ref_q)))  # once each
        order = np.argsort(rows[mine])
        np.testing.assert_array_equal(fc[mine][order], ref_fc)
        np.testing.assert_allclose(q[mine][order], ref_q, rtol=1e-9, atol=1e-15)


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (a zombie its parent has not reaped yet counts)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True
    except OSError:  # no /proc: ask the process table
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        return False


def _corrupt(folder) -> str:
    path = os.path.join(folder, "broken.npz")
    with open(path, "wb") as fh:
        fh.write(b"PK\x03\x04 this is not a zip archive")
    return path


# --------------------------------------------------------------------------- this process


def test_local_engine_matches_single_and_resumes(inputs, single, banana, tmp_path):
    out = tmp_path / "out"
    s = dataset.score_dataset(inputs, out, com=banana.com, block_size=BLOCK)
    assert (s.rows, s.computed, s.reused) == (44, 7, 0)
    _check_against(dataset.read_results(out), single, inputs)
    # An interrupted run: two parts lost. Resuming scores those two only; the others stay.
    parts = sorted(p for p in os.listdir(out) if p.startswith("part-"))
    for p in parts[1:3]:
        os.remove(out / p)
    os.remove(out / dataset.DONE)
    before = {p: os.stat(out / p).st_mtime_ns for p in parts[3:]}
    with pytest.raises(ValueError, match="resume"):
        dataset.score_dataset(inputs, out, com=banana.com, block_size=BLOCK)
    with pytest.raises(ValueError, match="block_size"):
        dataset.score_dataset(inputs, out, com=banana.com, block_size=4, resume=True)
    s = dataset.score_dataset(inputs, out, com=banana.com, block_size=BLOCK, resume=True)
    assert (s.rows, s.computed, s.reused) == (44, 2, 5)
    assert {p: os.stat(out / p).st_mtime_ns for p in parts[3:]} == before
    _check_against(dataset.read_results(out), single, inputs)


def test_cli_folder_glob_and_errors(inputs, single, banana, tmp_path, capsys):
    folder = os.path.dirname(inputs[0])
    com = [str(c) for c in banana.com]
    out = str(tmp_path / "cli")
    pattern = os.path.join(folder, "g*.*")
    args = ["score", pattern, "--com", *com, "--chunk", str(BLOCK), "-o", out, "--quiet"]
    assert cli.main(args) == 0
    _check_against(dataset.read_results(out), single, inputs)
    # A folder holding a corrupt file: a one-line error naming it; the others are scored.
    bad_dir = tmp_path / "in"
    bad_dir.mkdir()
    for p in inputs:
        os.link(p, bad_dir / os.path.basename(p))
    _corrupt(bad_dir)
    capsys.readouterr()
    out2 = str(tmp_path / "cli2")
    args = ["score", str(bad_dir), "--com", *com, "--chunk", str(BLOCK), "-o", out2, "--quiet"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "broken.npz" in err and "not an .npz" in err and len(err.splitlines()) == 1
    table = dataset.read_results(out2)
    assert table.num_rows == 44
    # A bad --torsion is refused in one line before any work.
    out3 = str(tmp_path / "cli3")
    soft = ["--contact-model", "soft", "--torsion", "-1"]
    assert cli.main(["score", pattern, "--com", *com, "-o", out3, "--quiet", *soft]) == 2
    assert "--torsion" in capsys.readouterr().err and not os.path.exists(out3)
    # No centre of mass anywhere (.csv files hold none): an error naming the file.
    with pytest.raises(dataset.DatasetError, match=r"g1\.csv: no centre of mass"):
        dataset.score_dataset(inputs[1], tmp_path / "nocom", block_size=BLOCK)


def _single_run(path, tmp_path, *options) -> tuple[np.ndarray, np.ndarray]:
    """``jaxgws score PATH OPTIONS --chunk 8`` in this process: ``(q, force_closure)``."""
    target = str(tmp_path / f"single_{len(os.listdir(tmp_path))}.npz")
    args = ["score", path, *map(str, options), "--chunk", str(BLOCK), "-o", target, "--quiet"]
    assert cli.main(args) == 0
    with np.load(target) as d:
        return d["q"], d["force_closure"]


def test_soft_fingers_and_a_com_per_row(inputs, banana, tmp_path):
    """Soft fingers, and one Parquet file of two objects with a com column per row, each against
    the single-process run of its own rows."""
    soft = ("--contact-model", "soft", "--torsion", 0.01)
    out = tmp_path / "soft"
    dataset.score_dataset(inputs[:1], out, com=banana.com, contact_model="soft", torsion=0.01,
                          block_size=BLOCK)  # fmt: skip
    single = {inputs[0]: _single_run(inputs[0], tmp_path, "--com", *banana.com, *soft)}
    _check_against(dataset.read_results(out), single, inputs[:1])
    # Two objects in one file: banana grasps, then drill grasps, each with its own com.
    drill = load_mesh("035_power_drill")
    parts = [(sample_grasps(m, 3, 12, method="antipodal", seed=60 + i), m.com)
             for i, m in enumerate((banana, drill))]  # fmt: skip
    mixed = str(tmp_path / "two_objects.parquet")
    contacts, normals = (
        np.concatenate([getattr(g, f) for g, _ in parts]) for f in ("contacts", "normals")
    )
    coms = np.concatenate([np.broadcast_to(c, (12, 3)) for _, c in parts])
    write_grasps(mixed, contacts, normals, coms, MU)
    out = tmp_path / "mixed"
    dataset.score_dataset(mixed, out, block_size=BLOCK)
    q = dataset.read_results(out).column("q").to_numpy()
    for i, (g, c) in enumerate(parts):
        alone = str(tmp_path / f"object{i}.npz")
        write_grasps(alone, g.contacts, g.normals, c, MU)
        ref, _ = _single_run(alone, tmp_path)
        np.testing.assert_allclose(q[12 * i : 12 * (i + 1)], ref, rtol=1e-9, atol=1e-15)


def test_sample_and_score_in_one_run(banana, tmp_path, capsys):
    """``sample=`` draws each block's grasps where it is scored: the result holds the grasps, they
    are the sampler's for the block's stream, Q is the single-process Q of those grasps with the
    mesh's com, and a resumed block samples the same grasps again."""
    spec = dataset.Sampling(count=20, contacts=3, seed=7)
    out = tmp_path / "sampled"
    s = dataset.score_dataset(["011_banana"], out, sample=spec, block_size=BLOCK)
    assert (s.rows, s.computed) == (20, 3)
    table = dataset.read_results(out)
    cols = [f"{k}{i}{a}" for i in range(3) for k in "pn" for a in "xyz"]
    grasp = np.stack([table.column(c).to_numpy() for c in cols], axis=1).reshape(20, 3, 2, 3)
    first = sample_grasps(
        banana, 3, BLOCK, method="antipodal", seed=spec.block_rng("011_banana", 0)
    )
    np.testing.assert_array_equal(grasp[:BLOCK, :, 0], first.contacts)
    np.testing.assert_array_equal(grasp[:BLOCK, :, 1], first.normals)
    path = str(tmp_path / "sampled.npz")
    write_grasps(path, grasp[:, :, 0], grasp[:, :, 1], banana.com, MU)
    ref_q, ref_fc = _single_run(path, tmp_path)
    np.testing.assert_allclose(table.column("q").to_numpy(), ref_q, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(table.column("force_closure").to_numpy(), ref_fc)
    # A lost part is sampled again identically; the command line resumes the same run.
    part = sorted(p for p in os.listdir(out) if p.startswith("part-"))[1]
    before = (out / part).read_bytes()
    os.remove(out / part)
    args = ["score", "011_banana", "--sample", 20, "--contacts", 3, "--seed", 7, "--chunk", BLOCK]
    args = [*map(str, args), "-o", str(out), "--resume", "--quiet"]
    assert cli.main(args) == 0
    assert (out / part).read_bytes() == before
    # User errors: one line, exit status 2, nothing written.
    for extra, words in (
        (["--sample", "0"], "--sample must be"),
        (["--sample", "5", "--contacts", "1"], "--contacts must be"),
        (["--sample", "5", "--mesh", "011_banana"], "drop --mesh"),
    ):
        bad = str(tmp_path / "bad")
        assert cli.main(["score", "011_banana", *extra, "-o", bad, "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1 and not os.path.exists(bad)
    with pytest.raises(ValueError, match="nor a bundled object"):
        dataset.score_dataset(["no_such_object"], tmp_path / "x", sample=spec)


def test_inputs_and_options_are_checked(inputs, tmp_path):
    with pytest.raises(ValueError, match="matches no file"):
        dataset.expand_inputs(str(tmp_path / "*.npz"))
    with pytest.raises(ValueError, match="no such file"):
        dataset.expand_inputs(str(tmp_path / "missing.npz"))
    assert dataset.expand_inputs([inputs[0], inputs[0], inputs[1]]) == inputs[:2]
    for kwargs, name in (
        ({"engine": "spark"}, "engine"),
        ({"block_size": 0}, "block_size"),
        ({"workers": 0}, "workers"),
        ({"address": "auto"}, "address"),
        ({"workers": 2}, "workers"),
        ({"mu": -1.0}, "mu"),
        ({"com": [0.0, 1.0]}, "com"),
        ({"contact_model": "sticky"}, "contact_model"),
        ({"torsion": 0.01}, "torsion"),
        ({"sample": dataset.Sampling(count=0)}, "sample.count"),
        ({"sample": dataset.Sampling(count=5, method="grid")}, "sample.method"),
    ):
        with pytest.raises(ValueError, match=name):
            dataset.score_dataset(inputs, tmp_path / "x", **kwargs)


# --------------------------------------------------------------------------- Ray


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster of 2 CPUs for the module."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    import logging

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_ray_two_workers_kill_and_corrupt_file(ray_cluster, inputs, single, banana, tmp_path):
    """One Ray run (actor start-up is the cost): 2 workers, one killed by pid mid-run, and an
    input whose header reads but whose grasps are bad, so a worker meets it. Every good row comes
    back exactly once with the single-process values; the bad file is named; a resume without it
    scores nothing again."""
    contacts = np.zeros((20, 3, 3))
    contacts[13, 1, 2] = np.nan
    bad = str(tmp_path / "nan_rows.npz")
    np.savez(bad, contacts=contacts, normals=np.ones((20, 3, 3)), com=banana.com)
    killed = []

    def kill_first_worker(done):
        if not killed:  # mid-run: more blocks are queued on both workers
            killed.append(done.pid)
            os.kill(done.pid, signal.SIGKILL)

    out = tmp_path / "ray"
    with pytest.raises(dataset.DatasetError, match=r"1 of 4 input files.*nan_rows\.npz: grasp 13"):
        dataset.score_dataset(
            [inputs[0], bad, *inputs[1:]],
            out,
            com=banana.com,
            engine="ray",
            workers=2,
            block_size=BLOCK,
            progress=kill_first_worker,
        )
    assert killed and killed[0] != os.getpid() and _gone(killed[0])
    _check_against(dataset.read_results(out), single, inputs)
    # The command line's --engine ray, resuming without the bad file: every block is kept.
    com = [str(c) for c in banana.com]
    summary = tmp_path / "summary.json"
    args = ["score", *inputs, "--com", *com, "--chunk", str(BLOCK), "-o", str(out), "--quiet"]
    args += ["--engine", "ray", "--resume", "--timings-json", str(summary)]
    assert cli.main(args) == 0
    s = json.loads(summary.read_text())
    assert (s["rows"], s["computed"], s["reused"], s["engine"]) == (44, 0, 7, "ray")
    _check_against(dataset.read_results(out), single, inputs)


def test_com_columns_are_read_and_checked(tmp_path):
    """A com per grasp round-trips through .csv and .parquet; half a com or two coms are errors."""
    from jaxgws.io import GraspFileError, grasp_file_info, read_grasps

    rng = np.random.default_rng(3)
    contacts, normals = rng.normal(size=(2, 5, 2, 3))
    com = rng.normal(size=(5, 3))
    for ext in ("csv", "parquet"):
        path = str(tmp_path / f"g.{ext}")
        write_grasps(path, contacts, normals, com, MU)
        np.testing.assert_array_equal(read_grasps(path).com, com)
        assert grasp_file_info(path).has_com
    half = tmp_path / "half.csv"
    lines = (tmp_path / "g.csv").read_text().splitlines()
    half.write_text("\n".join(line.rsplit(",", 1)[0] for line in lines) + "\n")
    with pytest.raises(
        GraspFileError, match=r"half\.csv: line 1: the header lacks column\(s\) comz"
    ):
        read_grasps(str(half))
    import pyarrow.parquet as pq

    both = str(tmp_path / "both.parquet")
    table = pq.read_table(str(tmp_path / "g.parquet"))
    pq.write_table(table.replace_schema_metadata({"com": "[0, 0, 0]"}), both)
    with pytest.raises(GraspFileError, match="both com columns and a com in the metadata"):
        read_grasps(both)
