#!/usr/bin/env python3
"""The Ray side of `agdo bench task --ray ADDRESS`: runs the benchmark's organize runs as Ray
tasks on a cluster and writes each run's files where the local benchmark writes them.

    python tools/ray_bench.py --address HOST:PORT --agdo /path/to/agdo --out OUT < runs.json

runs.json: {"runs": [{"run": "tie-1", "dir": "runs/tie-1", "args": ["organize", ...]}, ...],
"env": {...}}. `run` names the run in the events; `dir` is its folder under OUT
(`runs/<category>-<seed>`, `repeat-K/<category>-<seed>`); `args` are the organize arguments
without `--out`; `env` is added to each run's environment.

One task per run (`--cpus-per-run`, `--gpus-per-run`), retried up to `--max-retries` times when
its worker or node is lost. A task runs the agdo binary, which must exist at the same path on
every node, into a node-local temporary folder and returns that folder as a tar with the run's
log; the driver writes the files of a finished attempt only, into OUT/<dir>/ and OUT/<dir>.log,
so each run is counted once. Every task reports its start to a ledger actor on the head node;
a run started more than once was retried.

Standard output carries JSON lines, one event each:
    {"event": "connected", "address": ..., "nodes": [{"node_id", "hostname", "ip", "cpus", "gpus"}]}
    {"event": "started", "run": NAME, "node": NODE_ID, "hostname": ..., "attempt": N}
    {"event": "finished", "run": NAME, "node": ..., "hostname": ..., "attempts": N, "seconds": S,
     "exit_code": C}
    {"event": "failed", "run": NAME, "error": TEXT, "attempts": N}
    {"event": "summary", "nodes": [{"node_id", "hostname", "runs", "started"}], "retried": [NAME, ...],
     "wall_s": S}
    {"event": "error", "error": TEXT}   (fatal; the exit status is not 0)
Everything else (Ray's own messages) goes to standard error.
"""

from __future__ import annotations

import argparse
import io
import ipaddress
import json
import os
import shutil
import socket
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, TextIO

EVENTS: TextIO = sys.stdout


def emit(event: dict[str, Any]) -> None:
    EVENTS.write(json.dumps(event) + "\n")
    EVENTS.flush()


def fail(message: str) -> int:
    emit({"event": "error", "error": message})
    return 2


def give_up(message: str) -> None:
    emit({"event": "error", "error": message})
    os._exit(3)


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def split_address(address: str) -> tuple[str, int] | None:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def run_attempt(run_id: str, agdo: str, args: list[str], env: dict[str, str], ledger: Any) -> dict[str, Any]:
    """One attempt of one run, on whichever node Ray placed it."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    hostname = socket.gethostname()
    attempt = 0
    try:
        attempt = ray.get(ledger.start.remote(run_id, node, hostname), timeout=30)
    except Exception:  # the ledger is bookkeeping; the run goes on without it
        pass
    if not os.access(agdo, os.X_OK):
        raise FileNotFoundError(
            f"no agdo binary at {agdo} on node {node} ({hostname}): every node needs it at the same path"
        )
    tmp = Path(tempfile.mkdtemp(prefix="agdo-ray-"))
    try:
        run_dir = tmp / "run"
        log_path = tmp / "run.log"
        started = time.monotonic()
        with open(log_path, "wb") as log:
            import subprocess

            proc = subprocess.Popen(
                [agdo, *args, "--out", str(run_dir)],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, **env},
                cwd=tmp,
                preexec_fn=die_with_parent,
            )
            try:
                code = proc.wait()
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        seconds = time.monotonic() - started
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            if run_dir.is_dir():
                tar.add(run_dir, arcname=".")
        return {
            "node": node,
            "hostname": hostname,
            "attempt": attempt,
            "exit_code": code,
            "seconds": seconds,
            "log": log_path.read_bytes(),
            "tar": buf.getvalue(),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def die_with_parent() -> None:
    """The organize process (and the world it starts) ends with the worker that runs it, also
    when the worker's node is lost: Linux's parent-death signal."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Ledger:
    """Which run started on which node, in order (a Ray actor on the head node)."""

    def __init__(self) -> None:
        self.starts: list[tuple[str, str, str]] = []

    def start(self, run_id: str, node: str, hostname: str) -> int:
        self.starts.append((run_id, node, hostname))
        return sum(1 for s in self.starts if s[0] == run_id)

    def since(self, k: int) -> list[tuple[str, str, str]]:
        return self.starts[k:]


def write_run(dest: Path, result: dict[str, Any]) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(result["tar"]), mode="r") as tar:
        tar.extractall(dest, filter="data")
    dest.with_name(dest.name + ".log").write_bytes(result["log"])


def main() -> int:
    global EVENTS
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--address", required=True, help="the cluster's GCS address, HOST:PORT")
    parser.add_argument("--agdo", required=True, help="the agdo binary's path on every node")
    parser.add_argument("--out", required=True, type=Path, help="the benchmark's folder")
    parser.add_argument("--node-ip", help="this driver's address towards the cluster (_node_ip_address)")
    parser.add_argument("--cpus-per-run", type=float, default=1.0)
    parser.add_argument("--gpus-per-run", type=float, default=0.0)
    parser.add_argument("--max-retries", type=int, default=3, help="tries again of a run whose node is lost")
    parser.add_argument("--connect-timeout", type=float, default=30.0, help="seconds to connect")
    args = parser.parse_args()

    # Events keep standard output to themselves; anything else written there goes to stderr.
    EVENTS = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    try:
        spec = json.load(sys.stdin)
        runs: list[dict[str, Any]] = spec["runs"]
        for r in runs:
            if not (isinstance(r["run"], str) and isinstance(r["dir"], str) and isinstance(r["args"], list)):
                raise TypeError(f"run {r!r} needs run, dir and args")
            if Path(r["dir"]).is_absolute() or ".." in Path(r["dir"]).parts:
                raise ValueError(f"run {r['run']}: its folder {r['dir']} is not inside --out")
        env: dict[str, str] = spec.get("env", {})
    except (ValueError, KeyError, TypeError) as e:
        return fail(f"bad run list on standard input: {e}")
    hp = split_address(args.address)
    if hp is None:
        return fail(f"--ray {args.address}: expected HOST:PORT (the head's GCS address, e.g. 10.0.0.5:6379)")
    pinned = args.node_ip is not None and is_loopback(args.node_ip)
    if pinned:
        # A driver replaces a loopback address (the cluster's and its own) with the machine's
        # interface address, which a cluster bound to 127.0.0.1 does not answer on. With this
        # setting (Ray's default on Windows and macOS) the driver keeps loopback as it is.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError as e:
        return fail(f"ray is not importable by {sys.executable}: {e} (tools/setup.sh installs it)")

    # Ray itself retries an unreachable cluster for minutes: first the GCS port (where the
    # driver will look for it), then a bound on the whole connection.
    hosts = [hp[0]]
    if is_loopback(hp[0]) and not pinned:
        hosts.append(ray.util.get_node_ip_address())
    errors = []
    for host in hosts:
        try:
            socket.create_connection((host, hp[1]), timeout=min(args.connect_timeout, 5.0)).close()
            break
        except OSError as e:
            errors.append(str(e))
    else:
        return fail(f"cannot reach the Ray cluster at {args.address}: {'; '.join(errors)}")
    late = f"no answer from the Ray cluster at {args.address} within {args.connect_timeout:g} s"
    if pinned:
        late += (
            f" (with --node-ip {args.node_ip} the cluster must bind loopback too, as"
            " tools/ray_local_cluster.py does; `ray start` binds the machine's address)"
        )
    watchdog = threading.Timer(args.connect_timeout, give_up, [late])
    watchdog.daemon = True
    watchdog.start()

    started_at = time.monotonic()
    init: dict[str, Any] = {"address": args.address, "log_to_driver": False, "logging_level": "warning"}
    if args.node_ip:
        init["_node_ip_address"] = args.node_ip
    try:
        ray.init(**init)
    except Exception as e:  # ConnectionError, RuntimeError, TimeoutError by Ray version
        return fail(f"cannot connect to the Ray cluster at {args.address}: {e}")

    alive = [n for n in ray.nodes() if n.get("Alive")]
    nodes = [
        {
            "node_id": n["NodeID"],
            "hostname": n.get("NodeManagerHostname", ""),
            "ip": n.get("NodeManagerAddress", ""),
            "cpus": n.get("Resources", {}).get("CPU", 0),
            "gpus": n.get("Resources", {}).get("GPU", 0),
        }
        for n in alive
    ]
    watchdog.cancel()
    emit({"event": "connected", "address": args.address, "nodes": nodes})
    if not any(n["cpus"] >= args.cpus_per_run and n["gpus"] >= args.gpus_per_run for n in nodes):
        return fail(
            f"no node of the cluster at {args.address} offers {args.cpus_per_run:g} CPU and "
            f"{args.gpus_per_run:g} GPU per run (nodes: {nodes})"
        )

    # The ledger lives on the head node (which a lost worker node does not take with it), else
    # on the driver's.
    head = next((n for n in alive if "node:__internal_head__" in n.get("Resources", {})), None)
    target = head["NodeID"] if head else ray.get_runtime_context().get_node_id()
    ledger = (
        ray.remote(num_cpus=0)(Ledger)
        .options(scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=target, soft=False))
        .remote()
    )
    task = ray.remote(run_attempt).options(
        num_cpus=args.cpus_per_run, num_gpus=args.gpus_per_run, max_retries=args.max_retries
    )
    pending = {task.remote(r["run"], args.agdo, list(r["args"]), env, ledger): r for r in runs}

    seen = 0
    starts: dict[str, int] = {}
    hostnames: dict[str, str] = {n["node_id"]: n["hostname"] for n in nodes}
    started_on: dict[str, int] = {}
    finished_on: dict[str, int] = {}

    def poll_ledger() -> None:
        nonlocal seen
        try:
            new = ray.get(ledger.since.remote(seen), timeout=10)
        except Exception:
            return
        seen += len(new)
        for run_id, node, hostname in new:
            starts[run_id] = starts.get(run_id, 0) + 1
            hostnames[node] = hostname
            started_on[node] = started_on.get(node, 0) + 1
            attempt = starts[run_id]
            emit({"event": "started", "run": run_id, "node": node, "hostname": hostname, "attempt": attempt})

    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
        poll_ledger()
        for ref in ready:
            run = pending.pop(ref)
            run_id = run["run"]
            try:
                result = ray.get(ref)
            except Exception as e:  # retries exhausted, or the run raised (no binary, no disk)
                cause = getattr(e, "cause", None) or e
                text = str(cause).strip().splitlines()
                emit(
                    {
                        "event": "failed",
                        "run": run_id,
                        "error": f"{type(cause).__name__}: {text[-1] if text else ''}",
                        "attempts": starts.get(run_id, 0),
                    }
                )
                continue
            try:
                write_run(args.out / run["dir"], result)
            except (OSError, tarfile.TarError) as e:
                emit({"event": "failed", "run": run_id, "error": f"writing its files under {args.out}: {e}"})
                continue
            node = result["node"]
            hostnames[node] = result["hostname"]
            finished_on[node] = finished_on.get(node, 0) + 1
            emit(
                {
                    "event": "finished",
                    "run": run_id,
                    "node": node,
                    "hostname": result["hostname"],
                    "attempts": max(result["attempt"], starts.get(run_id, 0)),
                    "seconds": round(result["seconds"], 3),
                    "exit_code": result["exit_code"],
                }
            )
    poll_ledger()
    emit(
        {
            "event": "summary",
            "nodes": [
                {
                    "node_id": node,
                    "hostname": hostnames.get(node, ""),
                    "runs": finished_on.get(node, 0),
                    "started": started_on.get(node, 0),
                }
                for node in sorted(set(started_on) | set(finished_on))
            ],
            "retried": sorted(r for r, n in starts.items() if n > 1),
            "wall_s": round(time.monotonic() - started_at, 3),
        }
    )
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
