#!/usr/bin/env python3
"""A Ray cluster of several nodes on this machine, all on 127.0.0.1, for trying
`agdo bench task --ray` without other machines and for its test.

    python tools/ray_local_cluster.py --nodes 1 --cpus-per-node 1

starts a head and `--nodes` more nodes, prints one JSON line

    {"event": "ready", "address": "127.0.0.1:PORT", "head": NODE_ID, "nodes": [NODE_ID, ...],
     "pids": [...]}

and then reads commands on standard input, one a line:

    remove K   remove added node K (1 to --nodes), as a lost machine; answers
               {"event": "removed", "node": K, "node_id": ...}
    quit       shut the cluster down (so does the end of standard input)

Every node binds 127.0.0.1 only, with a small object store and no dashboard.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from typing import Any


def emit(event: dict[str, Any]) -> None:
    print(json.dumps(event), flush=True)


def node_pids(node: Any) -> list[int]:
    pids = []
    for infos in node.all_processes.values():
        for info in infos:
            if info.process is not None and info.process.poll() is None:
                pids.append(info.process.pid)
    return pids


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--nodes", type=int, default=1, help="nodes besides the head (default 1)")
    parser.add_argument("--cpus-per-node", type=int, default=1, help="CPUs of each node, the head's too")
    parser.add_argument("--object-store-mb", type=int, default=80, help="object store of each node (MB)")
    parser.add_argument("--ip", default="127.0.0.1", help="address every node binds (default 127.0.0.1)")
    args = parser.parse_args()
    if args.nodes < 0 or args.cpus_per_node < 1:
        parser.error("--nodes must be at least 0 and --cpus-per-node at least 1")

    try:
        from ray.cluster_utils import Cluster
    except ImportError as e:
        emit({"event": "error", "error": f"ray is not importable by {sys.executable}: {e}"})
        return 2

    common = {
        "num_cpus": args.cpus_per_node,
        "node_ip_address": args.ip,
        "object_store_memory": args.object_store_mb * 1024 * 1024,
    }
    cluster = Cluster(
        initialize_head=True,
        connect=False,
        head_node_args={**common, "include_dashboard": False},
    )
    try:
        added = [cluster.add_node(**common) for _ in range(args.nodes)]
        cluster.wait_for_nodes()
        # A terminating signal shuts the cluster down like `quit` (set after the nodes, whose
        # own handler would wait for a drain first).
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))

        def pids() -> list[int]:
            return node_pids(cluster.head_node) + [p for n in added if n is not None for p in node_pids(n)]

        emit(
            {
                "event": "ready",
                "address": cluster.address,
                "head": cluster.head_node.node_id,
                "nodes": [n.node_id for n in added],
                "pids": pids(),
            }
        )
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "quit":
                break
            if words[0] == "remove" and len(words) == 2 and words[1].isdigit():
                k = int(words[1])
                if not 1 <= k <= len(added) or added[k - 1] is None:
                    emit({"event": "error", "error": f"no added node {k} to remove"})
                    continue
                node = added[k - 1]
                cluster.remove_node(node, allow_graceful=False)
                added[k - 1] = None
                emit({"event": "removed", "node": k, "node_id": node.node_id})
            else:
                emit({"event": "error", "error": f"unknown command `{line.strip()}` (remove K, quit)"})
    finally:
        cluster.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
