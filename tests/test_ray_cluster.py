"""A sweep on a real two-node Ray cluster on this machine: a head and a worker node of one CPU
each, every node a ``ray start --block`` in its own process group. The worker node is killed
while it trains a run; the sweep ends by itself naming the runs it lost, and the same command
then finishes them on the head with exactly the results of an uninterrupted sweep.

The test stops only the processes it started (its nodes' process groups, never ``ray stop``),
with free ports picked at run time and its own Ray temp folder.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.ray

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")  # a dependency of ray

import torch  # noqa: E402

import crop_marl  # noqa: E402
from crop_marl.experiments.sweep import run_sweep  # noqa: E402
from crop_marl.experiments.sweep_jobs import TEMP_PREFIX  # noqa: E402
from crop_marl.experiments.sweep_ray import _ray_outcomes, lost_line  # noqa: E402
from crop_marl.experiments.sweep_spec import load_spec  # noqa: E402
from crop_marl.rl.rundir import POLICY_ENTRY, is_finished  # noqa: E402

# 3 runs on 2 CPUs: when the first ends, one run trains on each node
SPEC = """
name = "cluster"
seeds = 3
[defaults]
n_envs = 2
eval_every = 1024
hyperparams = { n_steps = 256, batch_size = 64 }
[[experiment]]
env = "HoleyGrid"
steps = 2048
[[method]]
observation = "full"
"""

TIMING_COLUMNS = ("wall_time", "eval_seconds")  # metrics.csv's only columns that may differ


def _free_ports(count: int, taken: set[int]) -> list[int]:
    """``count`` distinct free ports, none in ``taken``. The sockets are held open together while
    picking: a port picked and released one at a time can be handed out again (CI once gave the
    same port to two of a node's agents, and Ray refused to start)."""
    held: list[socket.socket] = []
    ports: list[int] = []
    try:
        while len(ports) < count:
            s = socket.socket()
            held.append(s)
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            if port not in taken:
                ports.append(port)
    finally:
        for s in held:
            s.close()
    taken.update(ports)
    return ports


class TwoNodeCluster:
    """A head and a worker node on this machine, one CPU each, each ``ray start --block`` in a
    process group of its own (so killing the group ends exactly that node). Every port is picked
    free; each node's tasks get their own ``TMPDIR``, as if the nodes were separate machines.

    Ray binds its servers to all interfaces and turns a loopback ``--node-ip-address`` into the
    host's address, so only the addresses given here are loopback.
    """

    def __init__(self, root: Path) -> None:
        self.root = root  # short: Ray's socket paths must stay under 108 bytes
        self.taken: set[int] = set()  # every port given to either node, never given twice
        (self.port,) = _free_ports(1, self.taken)
        self.address = f"127.0.0.1:{self.port}"
        self.nodes: dict[str, subprocess.Popen[bytes]] = {}
        self.task_tmp: dict[str, Path] = {}

    def start(self, name: str, *args: str) -> None:
        agent_http, agent_grpc, runtime_env, metrics = _free_ports(4, self.taken)
        tmp = self.root / f"{name}-tmp"
        tmp.mkdir()
        self.task_tmp[name] = tmp
        code = str(Path(crop_marl.__file__).resolve().parents[1])  # the nodes run this checkout
        env = {
            **os.environ,
            "TMPDIR": str(tmp),
            "RAY_DISABLE_USAGE_STATS": "1",
            # a loaded machine can take longer than Ray's default 10 s to register a raylet
            "RAY_raylet_start_wait_time_s": "120",
            "PYTHONPATH": os.pathsep.join(filter(None, [code, os.environ.get("PYTHONPATH")])),
        }
        cmd = [
            sys.executable,
            "-m",
            "ray.scripts.scripts",
            "start",
            "--block",
            "--num-cpus=1",
            "--num-gpus=0",
            "--object-store-memory=100000000",
            "--disable-usage-stats",
            f"--temp-dir={self.root / 'ray'}",
            "--min-worker-port=0",  # any free port, not Ray's shared default range
            "--max-worker-port=0",
            f"--dashboard-agent-listen-port={agent_http}",
            f"--dashboard-agent-grpc-port={agent_grpc}",
            f"--runtime-env-agent-port={runtime_env}",
            f"--metrics-export-port={metrics}",
            *args,
        ]
        with open(self.root / f"{name}.log", "wb") as log:
            self.nodes[name] = subprocess.Popen(
                cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

    def start_head(self) -> None:
        dashboard, client_server = _free_ports(2, self.taken)
        self.start(
            "head",
            "--head",
            f"--port={self.port}",
            "--include-dashboard=false",
            f"--dashboard-port={dashboard}",
            f"--ray-client-server-port={client_server}",
        )
        self._wait(lambda: (self.root / "ray" / "ray_current_cluster").is_file(), "the head")

    def start_worker(self) -> None:
        self.start("worker", f"--address={self.address}")
        probe = (
            "import ray, sys, time\n"
            "ray.init(address=sys.argv[1], log_to_driver=False)\n"
            "end = time.monotonic() + 60\n"
            "while ray.cluster_resources().get('CPU', 0) < 2 and time.monotonic() < end:\n"
            "    time.sleep(0.5)\n"
            "sys.exit(ray.cluster_resources().get('CPU', 0) < 2)\n"
        )
        done = subprocess.run(
            [sys.executable, "-c", probe, self.address], capture_output=True, timeout=120
        )
        assert done.returncode == 0, f"the worker node did not join: {self.logs()}"

    def _wait(self, ready: Callable[[], bool], what: str, seconds: float = 120) -> None:
        end = time.monotonic() + seconds
        while not ready():
            assert time.monotonic() < end, f"{what} did not start in {seconds:.0f} s: {self.logs()}"
            assert all(p.poll() is None for p in self.nodes.values()), self.logs()
            time.sleep(0.2)

    def logs(self) -> str:
        return "\n".join(
            f"--- {log.name}\n{log.read_text(errors='replace')[-3000:]}"
            for log in sorted(self.root.glob("*.log"))
        )

    def kill(self, name: str) -> None:
        """SIGKILL the node's whole process group: its raylet, agents and task workers."""
        proc = self.nodes[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)

    def alive(self, name: str) -> list[int]:
        """The node's processes still running (zombies not counted)."""
        pgid = self.nodes[name].pid
        left = []
        for proc in psutil.process_iter():
            with contextlib.suppress(psutil.Error, OSError):
                if os.getpgid(proc.pid) == pgid and proc.status() != psutil.STATUS_ZOMBIE:
                    left.append(proc.pid)
        return left


@pytest.fixture
def cluster() -> Iterator[TwoNodeCluster]:
    root = Path(tempfile.mkdtemp(prefix="cm-ray-", dir="/tmp"))
    nodes = TwoNodeCluster(root)
    try:
        t0 = time.monotonic()
        nodes.start_head()
        nodes.start_worker()
        print(f"cluster up in {time.monotonic() - t0:.0f} s")
        yield nodes
    finally:
        for name in nodes.nodes:
            nodes.kill(name)
        end = time.monotonic() + 30
        while any(nodes.alive(n) for n in nodes.nodes) and time.monotonic() < end:
            time.sleep(0.2)
        left = {n: nodes.alive(n) for n in nodes.nodes}
        shutil.rmtree(root, ignore_errors=True)
        assert not any(left.values()), f"processes of the test's nodes still run: {left}"


def _metrics(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return [
            {k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(f)
        ]


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    with zipfile.ZipFile(run_dir / "model.zip") as archive:
        return torch.load(io.BytesIO(archive.read(POLICY_ENTRY)), weights_only=True)


def _same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _sweep(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def _finish(proc: subprocess.Popen[bytes], seconds: float, log: Path, what: str) -> str:
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail(f"{what} did not end in {seconds:.0f} s:\n{log.read_text()[-3000:]}")
    return log.read_text()


def test_a_run_lost_with_its_node_or_worker_is_named_lost(tmp_path: Path) -> None:
    spec = tmp_path / "cluster.toml"
    spec.write_text(SPEC, encoding="utf-8")
    run = load_spec(spec).runs()[0]
    died = ray.exceptions.NodeDiedError("Task failed because the node it was running on is dead")

    class DeadNode:  # ray.get of a task whose node died
        exceptions = ray.exceptions

        @staticmethod
        def get(ref: object) -> None:
            raise died

    [outcome] = _ray_outcomes(DeadNode, "ref", [run], tmp_path / "out", 1.0)
    assert outcome.status == "failed"
    assert outcome.message == "lost: the Ray node it ran on died (NodeDiedError)"
    error = (run.run_dir(tmp_path / "out") / "error.txt").read_text()
    assert "NodeDiedError: Task failed because the node it was running on is dead" in error
    worker = ray.exceptions.WorkerCrashedError()
    assert lost_line(ray, worker) == "lost: its Ray worker process died (WorkerCrashedError)"
    assert lost_line(ray, ray.exceptions.OutOfMemoryError("killed")).startswith("lost: ")
    assert lost_line(ray, ValueError("a bug in the task")) is None


@pytest.mark.slow
@pytest.mark.skipif(os.name != "posix", reason="process groups")
def test_a_sweep_loses_a_node_and_the_same_command_finishes_it(
    cluster: TwoNodeCluster, tmp_path: Path
) -> None:
    spec = tmp_path / "cluster.toml"
    spec.write_text(SPEC, encoding="utf-8")
    runs = load_spec(spec).runs()
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "crop_marl.cli", "sweep", str(spec), "--out", str(out)]
    cmd += ["--backend", "ray", "--address", cluster.address]

    t0 = time.monotonic()
    sweep = _sweep(cmd, tmp_path / "first.log")
    try:
        killed = None  # the run the worker node trains when it dies
        end = time.monotonic() + 300
        while killed is None and time.monotonic() < end and sweep.poll() is None:
            finished = [r for r in runs if is_finished(r.run_dir(out))]
            training = [
                p.name
                for p in cluster.task_tmp["worker"].glob(f"{TEMP_PREFIX}*/*")
                if p.is_dir() and (p / "config.json").is_file()
            ]
            if finished and training:
                killed_at = time.monotonic()
                cluster.kill("worker")
                killed = training[0]
            time.sleep(0.1)
        assert killed is not None, (
            "no moment with a run finished and one training on the worker node:\n"
            + (tmp_path / "first.log").read_text()
        )
        noticed = None  # seconds from the kill to the sweep's line for the lost run
        while noticed is None and sweep.poll() is None and time.monotonic() < killed_at + 240:
            if ": lost: " in (tmp_path / "first.log").read_text():
                noticed = time.monotonic() - killed_at
            time.sleep(0.1)
        first = _finish(sweep, 240, tmp_path / "first.log", "the sweep after its worker node died")
        ended = time.monotonic() - killed_at
    finally:
        if sweep.poll() is None:
            os.killpg(sweep.pid, signal.SIGKILL)
            sweep.wait()
    assert sweep.returncode == 1, first
    lost = {r.key for r in runs if not is_finished(r.run_dir(out))}
    assert f"HoleyGrid/{killed}" in lost and len(lost) < len(runs), first
    summary = first[first.index("sweep finished") :]
    assert f"{len(runs) - len(lost)}/{len(runs)} runs finished" in summary, first
    named = set(re.findall(r"failed (\S+): lost: ", summary))
    assert named == lost, first  # every lost run named as lost, no other
    assert not cluster.alive("worker")

    t1 = time.monotonic()
    rerun = _sweep(cmd, tmp_path / "rerun.log")
    again = _finish(rerun, 240, tmp_path / "rerun.log", "the rerun on the head node")
    assert rerun.returncode == 0, again
    assert f"{len(runs)}/{len(runs)} runs finished ({len(runs) - len(lost)} before" in again
    assert not list(cluster.task_tmp["head"].glob(f"{TEMP_PREFIX}*")), "a task left its folder"

    t2 = time.monotonic()
    reference = tmp_path / "reference"  # the same runs, uninterrupted, on the local backend
    assert run_sweep(spec, reference, workers=2).exit_code == 0
    print(
        f"sweep {t1 - t0:.0f} s (the lost run named {noticed or float('nan'):.1f} s and the "
        f"sweep ended {ended:.1f} s after the kill), rerun {t2 - t1:.0f} s, "
        f"reference {time.monotonic() - t2:.0f} s"
    )
    for run in runs:
        ours, theirs = run.run_dir(out), run.run_dir(reference)
        assert _metrics(ours) == _metrics(theirs), run.key
        assert _same_weights(_weights(ours), _weights(theirs)), run.key
    # the weights tell the seeds apart, so equal weights are not a coincidence
    assert not _same_weights(_weights(runs[0].run_dir(out)), _weights(runs[1].run_dir(out)))
