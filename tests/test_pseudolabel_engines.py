"""Pseudo-labelling engines and the CLI: SIGKILL + restart, worker processes, Ray, real data."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fitting.pseudolabel import (
    PseudoLabelConfig,
    load_accepted_labels,
    load_labels,
    pseudo_label,
    read_manifest,
)
from fitting.pseudolabel.shards import MANIFEST
from tests.conftest import shared_path
from tests.test_pseudolabel import FAST_FIT, fast_cfg, make_dog_collection

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "pseudo_label.py"
FAST_ARGS = [
    "--quadruped-model",
    "builtin_quadruped",
    "--fit-yaw-hypotheses",
    "4",
    "--fit-quadruped-rigid-iterations",
    "20",
    "--fit-select-iterations",
    "10",
    "--fit-quadruped-pose-iterations",
    "30",
    "--fit-silhouette-iterations",
    "10",
    "--fit-mimic-iterations",
    "0",
    "--init",
    "keypoints",  # the in-process baseline has no learned start either
    "--no-progress",
    "--no-report",
]


@pytest.fixture(scope="module")
def dogs(tmp_path_factory):
    return make_dog_collection(tmp_path_factory.mktemp("dogs_engines"), 5)


IDS = [f"dog{k:03d}" for k in range(6)]


@pytest.fixture(scope="module")
def baseline(dogs, tmp_path_factory):
    """In-process labels with batches of 2 (what the other engines must reproduce)."""
    ann, imgs = dogs
    out = tmp_path_factory.mktemp("baseline") / "out"
    pseudo_label(ann, out, imgs, fast_cfg(batch_size=2), progress=False, report=False)
    return load_labels(out, False)


def _lines(out: Path) -> int:
    p = out / MANIFEST
    return p.read_bytes().count(b"\n") if p.exists() else 0


def _check_complete(out: Path, ids: list[str]) -> list[dict]:
    recs = read_manifest(out)
    got = [r["id"] for r in recs]
    assert sorted(got) == sorted(ids), "each id exactly once"
    assert _lines(out) == len(ids)
    referenced = set()
    for r in recs:
        if r["shard"] is None:
            assert r["status"] == "failed"
            continue
        with np.load(out / r["shard"], allow_pickle=False) as z:
            assert str(z["id"][r["row"]]) == r["id"]
            assert np.isfinite(z["betas"][r["row"]]).all()
        referenced.add(r["shard"])
    on_disk = {f"shards/{p.name}" for p in (out / "shards").iterdir()}
    assert on_disk == referenced, "no unreferenced or temporary shard files after a finished run"
    return recs


def _run_until(cmd: list[str], out: Path, lines: int, timeout: float = 120.0):
    """Start ``cmd``; SIGKILL it once the manifest has at least ``lines`` lines."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while _lines(out) < lines:
        if proc.poll() is not None:
            raise AssertionError(f"run ended before the kill: {proc.stderr.read().decode()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("run too slow")
        time.sleep(0.02)
    children = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return children


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        st = Path(f"/proc/{pid}/stat").read_text().split()
    except OSError:
        return False
    return st[2] != "Z"


def test_sigkill_and_restart_lose_and_duplicate_nothing(dogs, tmp_path):
    ann, imgs = dogs
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        str(SCRIPT),
        str(ann),
        "--out",
        str(out),
        "--images",
        str(imgs),
        "--batch-size",
        "1",
        "--shard-size",
        "1",
        *FAST_ARGS,
    ]
    _run_until(cmd, out, 1)
    n1 = _lines(out)
    assert 1 <= n1 <= 3
    _run_until(cmd, out, n1 + 2)  # a second kill further on
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    recs = _check_complete(out, IDS)
    assert sum(r["status"] == "failed" for r in recs) == 1
    assert len(load_accepted_labels(out)["id"]) == sum(r["accepted"] for r in recs)


def test_two_workers_match_in_process_and_survive_kill(dogs, baseline, tmp_path):
    ann, imgs = dogs
    out = tmp_path / "workers"
    cmd = [
        sys.executable,
        str(SCRIPT),
        str(ann),
        "--out",
        str(out),
        "--images",
        str(imgs),
        "--batch-size",
        "2",
        "--shard-size",
        "2",
        "--workers",
        "2",
        *FAST_ARGS,
    ]
    children = _run_until(cmd, out, 1)
    assert children, "worker processes were started"
    t0 = time.monotonic()
    while any(_alive(c) for c in children) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert not any(_alive(c) for c in children), "workers exit when the parent is killed"
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    _check_complete(out, IDS)
    a, b = baseline, load_labels(out, False)
    order = np.argsort(b["id"])
    assert a["id"].tolist() == sorted(a["id"].tolist()) == b["id"][order].tolist()
    # same batches: the same labels up to float rounding (1 torch thread in the workers)
    np.testing.assert_allclose(a["betas"], b["betas"][order], atol=1e-5)


def test_ray_missing_gives_clear_error(dogs, tmp_path, monkeypatch):
    from fitting.pseudolabel.engine_ray import RayUnavailableError

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    ann, imgs = dogs
    with pytest.raises(RayUnavailableError, match="not installed"):
        pseudo_label(ann, tmp_path / "r", imgs, fast_cfg(engine="ray"), progress=False)
    # the CLI turns it into an error message and exit status 3
    fake = tmp_path / "fake"
    (fake / "ray").mkdir(parents=True)
    (fake / "ray" / "__init__.py").write_text("raise ImportError('blocked for the test')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake), str(ROOT)])}
    r = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            str(ann),
            "--out",
            str(tmp_path / "c"),
            "--images",
            str(imgs),
            "--engine",
            "ray",
            *FAST_ARGS,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 3 and "not installed" in r.stderr, r.stderr


def test_ray_unreachable_gives_clear_error(monkeypatch):
    from fitting.pseudolabel import engine_ray
    from fitting.pseudolabel.engine_ray import RayUnavailableError, check_reachable

    with socket.socket() as srv:  # a port nobody listens on: bind, then close
        srv.bind(("127.0.0.1", 0))
        port = srv.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(RayUnavailableError, match="cannot reach"):
        check_reachable(f"127.0.0.1:{port}")
    with pytest.raises(RayUnavailableError, match="cannot reach"):
        check_reachable(f"ray://127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10
    check_reachable(None)
    check_reachable("auto")

    # errors raised by ray.init itself are wrapped too
    class FakeRay:
        @staticmethod
        def is_initialized():
            return False

        @staticmethod
        def init(**kw):
            raise ConnectionError("no cluster")

    monkeypatch.setattr(engine_ray, "_import_ray", lambda: FakeRay)
    with pytest.raises(RayUnavailableError, match="cannot reach.*no cluster"):
        engine_ray.RayEngine(fast_cfg(engine="ray"), {"quadruped"}, address="auto")


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install demr[distributed])")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_engine_streams_into_the_same_shards(dogs, baseline, local_ray, tmp_path):
    ann, imgs = dogs
    out = tmp_path / "ray"
    s = pseudo_label(
        ann,
        out,
        imgs,
        fast_cfg(engine="ray", workers=2, batch_size=2),
        progress=False,
        report=False,
    )
    assert s.fitted == 6
    _check_complete(out, IDS)
    a, b = baseline, load_labels(out, False)
    assert a["id"].tolist() == b["id"].tolist()
    np.testing.assert_allclose(a["betas"], b["betas"], atol=1e-5)


def test_cli_contract(dogs, tmp_path):
    ann, imgs = dogs
    out = tmp_path / "cli"
    cfg = tmp_path / "cfg.json"
    r = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--save-config",
            str(cfg),
            "--workers",
            "3",
            "--quality-max-kp-err-norm",
            "0.07",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    saved = json.loads(cfg.read_text())
    assert saved["workers"] == 3 and saved["quality"]["max_kp_err_norm"] == 0.07
    r = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            str(ann),
            "--out",
            str(out),
            "--images",
            str(imgs),
            "--export-priors",
            str(tmp_path / "t.npz"),
            *FAST_ARGS[:-1],
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "accepted" in r.stdout
    assert (out / "report.json").is_file() and (tmp_path / "t.npz").is_file()
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "build_priors.py"),
            "table",
            str(tmp_path / "t.npz"),
            "--out",
            str(tmp_path / "prior.npz"),
            "--n-folds",
            "0",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "prior.npz").is_file()


def test_real_stanford_extra_sample(tmp_path):
    ann = shared_path("data", "stanford_extra_sample", "StanfordExtra_sample_dev.json")
    s = pseudo_label(
        ann,
        tmp_path / "se",
        cfg=PseudoLabelConfig(fit=FAST_FIT, quadruped_model="builtin_quadruped", batch_size=12),
        progress=False,
    )
    assert s.instances == 12 and s.failed == 0
    # the fast schedule still gives usable dog labels for a good part of the sample
    assert s.accepted >= 3
    recs = read_manifest(tmp_path / "se")
    assert all(r["has_mask"] and r["iou"] is not None for r in recs)
    assert (tmp_path / "se" / "contact_sheet.png").stat().st_size > 10_000
