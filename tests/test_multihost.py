"""``dobjax evaluate`` on two processes joined by ``jax.distributed`` gives the one-process summary.

Two local processes (a coordinator on a free localhost port, the CPU backend with its gloo
collectives, one device each) run the command line as a multi-host job does: each calls
``jax.distributed.initialize`` and then ``tuning.cli.main(["evaluate", ...])``. The mesh spans
both processes' devices, each simulates its own shard of every chunk, the results are gathered
and process 0 alone writes the files. The same evaluation in this process (one device) must give
the same summary. Every subprocess has a bounded timeout, so the test cannot hang.
"""

import json
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT, cli_env

from tuning import cli

# processes of their own, tens of seconds each to start: CI runs them in its slow step
pytestmark = [pytest.mark.expensive, pytest.mark.slow]

TUNED = str(ROOT / "results" / "tuned_dob.json")
N, CHUNK = 64, 24  # three chunks of 12 per process, the last padded by 8
CONFIG = {"simulation": {"horizon": 0.2}, "evaluation": {"seed": 5}}
TIMEOUT_S = 240

LAUNCHER = textwrap.dedent(
    """
    import sys
    import jax
    address, process, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    jax.distributed.initialize(
        coordinator_address=address, num_processes=2, process_id=process,
        initialization_timeout=120,
    )
    from tuning import cli
    sys.exit(cli.main(argv))
    """
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def evaluate_args(cfg: Path, out: Path) -> list[str]:
    return [
        "evaluate", "--gains", TUNED, "--config", str(cfg), "--scenarios", str(N),
        "--chunk", str(CHUNK), "--out", str(out),
    ]  # fmt: skip


def start(tmp: Path):
    """The two processes, started at once (they compile while this process runs its own)."""
    cfg = tmp / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    env = cli_env(JAX_PLATFORMS="cpu", DOBJAX_CPU_DEVICES=1, DOBJAX_CACHE_DIR="")
    address = f"localhost:{free_port()}"
    procs = []
    for i in range(2):
        args = evaluate_args(cfg, tmp / f"out{i}")
        argv = [sys.executable, "-c", LAUNCHER, address, str(i), *args]
        procs.append(
            subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp, env=env
            )
        )
    return cfg, procs


def collect(procs) -> list[tuple[int, str, str]]:
    """Each process's exit code, stdout and stderr; a process still running after
    :data:`TIMEOUT_S` is killed, and so is the other."""
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=TIMEOUT_S)
            results.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return results


def test_two_processes_give_the_one_process_summary(tmp_path, capsys):
    cfg, procs = start(tmp_path)
    try:
        assert cli.main(evaluate_args(cfg, tmp_path / "one")) == 0
    finally:
        results = collect(procs)
    capsys.readouterr()
    for i, (code, _, err) in enumerate(results):
        assert code == 0, f"process {i}: {err[-3000:]}"
    two = json.loads((tmp_path / "out0" / "summary.json").read_text())
    assert two["execution"]["processes"] == 2 and len(two["execution"]["devices"]) == 2
    assert two["execution"]["chunk"] == CHUNK and two["execution"]["chunks"] == 3
    assert list((tmp_path / "out1").iterdir()) == []  # process 0 alone writes
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert one["execution"]["processes"] == 1 and len(one["execution"]["devices"]) == 1
    assert set(one["gain_sets"]) == set(two["gain_sets"]) == {"paper", "tuned_dob"}
    for label, a in one["gain_sets"].items():
        b = two["gain_sets"][label]
        assert a["n"] == b["n"] == N
        for key in ("diverged", "diverged_index", "worst"):
            assert a[key] == b[key], (label, key)
        assert a["influence"]["parameter"] == b["influence"]["parameter"]
        for key in ("rms_error", "weighted_rms_error", "rms_control", "max_abs_error"):
            for stat in a[key]:
                np.testing.assert_allclose(a[key][stat], b[key][stat], rtol=1e-12, atol=0)
    # the per-scenario table too: the same rows
    rows_one = (tmp_path / "one" / "scenarios.csv").read_text().splitlines()
    rows_two = (tmp_path / "out0" / "scenarios.csv").read_text().splitlines()
    assert len(rows_one) == len(rows_two) == 1 + 2 * N
    assert rows_one[0] == rows_two[0]
