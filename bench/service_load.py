"""Load benchmark of the Zenoh service (loopback only, bounded in count and time).

A real ``treeslam serve`` subprocess ingests a simulated drive published as
ROS 2 CDR at real time (10 Hz lidar, 200 Hz IMU, 50 Hz odometry) while
``--clients`` query sessions each ask ``trees/**?near=..;radius=15;min_dbh=..``
at ``--qps`` per client. The service starts from a state folder holding the
site's true tree list (so every query has real work), which is what a
restarted service serves. A bare Zenoh queryable replying the same bytes is
measured in the same run as the peer (the floor of Zenoh + Python). The client
sessions are opened before the drive starts, so the queries overlap all of it;
the CPU that the pipeline child (and its graph back end), the service and this process (clients and
feeder) used during the drive is printed, with the child's CPU per scan (what
10 Hz needs of a core, against what it got).

    nice -n 10 .venv/bin/python bench/service_load.py              # 50 clients x 20 q/s, 10 s drive
    nice -n 10 .venv/bin/python bench/service_load.py --clients 10 --duration 5
    nice -n 10 .venv/bin/python bench/service_load.py --clients 0     # ingest alone
    nice -n 10 .venv/bin/python bench/service_load.py --graph '{"keyframe": {"distance_m": 1.0}}'  # a peer config
    nice -n 10 .venv/bin/python bench/service_load.py --blas-threads 2   # OpenBLAS's own thread default, as before treeslam.blas
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from frontend_perf import process_cpu_s  # noqa: E402

from treeslam.blas import environment_with_threads  # noqa: E402


def _encode_drive(site: str, duration: float, topics) -> list[tuple[float, str, bytes]]:
    import sim  # noqa: F401  (import order of the sim package)
    from sim.api import simulate_events
    from sim.rosmsg import imu_to_ros, odom_to_ros, scan_to_ros, typestore

    ts = typestore("ros2")
    enc = {
        "scan": (topics.lidar.strip("/"), scan_to_ros, "sensor_msgs/msg/PointCloud2"),
        "imu": (topics.imu.strip("/"), imu_to_ros, "sensor_msgs/msg/Imu"),
        "odom": (topics.odom.strip("/"), odom_to_ros, "nav_msgs/msg/Odometry"),
    }
    out = []
    for kind, t, msg in simulate_events(site=site, duration=duration, seed=2):
        key, to_ros, msgtype = enc[kind]
        out.append((t, key, bytes(ts.serialize_cdr(to_ros(msg, ts), msgtype))))
    return out


def _truth_trees(site: str):
    import sim  # noqa: F401
    from sim.forest import build_forest
    from slam.types import TreeRecord

    return [
        TreeRecord(tree_id=i, x=t.x_bh, y=t.y_bh, z_ground=t.z_ground, dbh_m=t.dbh_m, dbh_sigma_m=0.01, status="ok", n_observations=1, updated_at=0.0)
        for i, t in enumerate(build_forest(site, 2).trees)
    ]


def _open_clients(port: int, n_clients: int) -> list:
    """n client sessions connected to ``port`` (opened before the drive: on a loaded machine this takes seconds)."""
    from service.session import loopback_session, open_session

    sessions = [open_session(loopback_session(connect=[port])) for _ in range(n_clients)]
    time.sleep(1.0)
    return sessions


def _query_clients(sessions: list, prefix: str, qps: float, seconds: float, extent: np.ndarray):
    """Each session asks qps queries/s for ``seconds``, then is closed; returns latencies (s), errors, timeouts."""
    n_clients = len(sessions)
    latencies: list[float] = []
    errors = [0]
    timeouts = [0]
    lock = threading.Lock()
    start = time.monotonic() + 0.2

    def client(k: int) -> None:
        rng = np.random.default_rng(k)
        session = sessions[k]
        local = []
        n = int(seconds * qps)
        for i in range(n):
            due = start + (i + rng.uniform()) / qps
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            x, y = rng.uniform(extent[0], extent[1]), rng.uniform(extent[2], extent[3])
            selector = f"{prefix}/trees/**?near={x:.2f},{y:.2f};radius=15;min_dbh=0.2"
            t0 = time.perf_counter()
            replies = list(session.get(selector, timeout=2.0))
            dt = time.perf_counter() - t0
            if not replies:
                with lock:
                    timeouts[0] += 1
                continue
            if replies[0].ok is None:
                with lock:
                    errors[0] += 1
                continue
            json.loads(replies[0].ok.payload.to_bytes())
            local.append(dt)
        with lock:
            latencies.extend(local)

    threads = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(n_clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=seconds + 30)
    for s in sessions:
        s.close()
    return np.array(latencies), errors[0], timeouts[0]


def _children(pid: int | None) -> list[int]:
    """The pids a process started (Linux /proc; none when it is gone): the pipeline child's graph back end."""
    out: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
    except (OSError, TypeError, ValueError):
        pass
    return out


def _status(session, prefix: str) -> dict:
    replies = list(session.get(f"{prefix}/status", timeout=5.0))
    return json.loads(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok is not None else {}


def _figures(name: str, lat: np.ndarray, sent: int, errors: int, timeouts: int) -> dict:
    ms = lat * 1e3
    fig = {
        "queries_sent": sent,
        "answered": int(len(lat)),
        "errors": errors,
        "timeouts": timeouts,
        "median_ms": round(float(np.median(ms)), 2) if len(ms) else None,
        "p99_ms": round(float(np.percentile(ms, 99)), 2) if len(ms) else None,
        "max_ms": round(float(ms.max()), 2) if len(ms) else None,
    }
    print(f"{name:>22}: " + ", ".join(f"{k}={v}" for k, v in fig.items()))
    return fig


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--qps", type=float, default=20.0, help="queries per second per client")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of simulated drive (and of queries)")
    parser.add_argument("--site", default="young")
    parser.add_argument("--mode", choices=["graph", "icp"], default=None, help="slam.mode of the service (default: the config's)")
    parser.add_argument("--ring", type=int, default=None, help="service.queues.lidar_ring (default: the config's)")
    parser.add_argument("--graph", default="", help='JSON of slam.graph overrides for the service, e.g. an older '
                        'configuration measured beside the default: \'{"keyframe": {"distance_m": 1.0}}\'')
    parser.add_argument("--blas-threads", type=int, default=None, help="OPENBLAS_NUM_THREADS for the service and its "
                        "children (default: unset, so treeslam's one thread; the core count is OpenBLAS's own default)")
    parser.add_argument("--peer-seconds", type=float, default=3.0, help="seconds of the bare-queryable peer run")
    args = parser.parse_args()
    if not (0 <= args.clients <= 200 and 0 < args.qps <= 100 and 0 < args.duration <= 120):
        parser.error("bounded benchmark: 0-200 clients, <= 100 q/s each, <= 120 s")

    import zenoh

    from service.session import free_tcp_port, loopback_session, open_session
    from service.state import ServiceState
    from service.trees import TreeStore
    from treeslam.config import load_config

    config = load_config()
    prefix = config.service.key_prefix
    print(f"encoding a {args.duration:g} s drive through '{args.site}' ...", flush=True)
    drive = _encode_drive(args.site, args.duration, config.sensors.topics)
    n_scans = sum(1 for _, key, _ in drive if key == config.sensors.topics.lidar.strip("/"))
    trees = _truth_trees(args.site)
    xy = np.array([[t.x, t.y] for t in trees])
    extent = np.array([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        store = TreeStore()
        state = ServiceState(tmp / "state")
        state.commit_scan(store.apply(trees), {"seq": store.seq, "id_offset": 0})
        state.close()
        port = free_tcp_port()
        config_path = tmp / "service.yaml"
        config_path.write_text(
            "service:\n"
            f"  session: {{mode: peer, listen: ['tcp/127.0.0.1:{port}'], multicast_scouting: false}}\n"
            f"  state: {{dir: '{tmp / 'state'}'}}\n"
            + (f"  queues: {{lidar_ring: {args.ring}}}\n" if args.ring else "")
            + ("slam:\n" if args.mode or args.graph else "")
            + (f"  mode: {args.mode}\n" if args.mode else "")
            + (f"  graph: {json.dumps(json.loads(args.graph))}\n" if args.graph else "")
        )
        service_log = open(tmp / "service.log", "wb")  # a file, not an unread pipe: a full pipe would block the service's logging
        service = subprocess.Popen([sys.executable, "-m", "treeslam.cli", "serve", "--config", str(config_path)], cwd=REPO,
                                   stderr=service_log, env=environment_with_threads(args.blas_threads))
        try:
            feeder_session = open_session(loopback_session(connect=[port]))
            time.sleep(3.0)

            feed_seconds: list[float] = []  # how long publishing the drive took (10 Hz needs its own duration)

            def feed() -> None:
                wall0, t0 = time.monotonic(), drive[0][0]
                for t, key, payload in drive:
                    delay = wall0 + (t - t0) - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    feeder_session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                feed_seconds.append(time.monotonic() - wall0)

            deadline = time.monotonic() + 30.0  # a loaded machine starts the service late: wait for its alive token
            while time.monotonic() < deadline and not list(feeder_session.liveliness().get(f"{prefix}/alive", timeout=2.0)):
                time.sleep(0.2)
            time.sleep(0.5)  # the token is declared last: the subscriptions have reached this session by now
            child_pid = (_status(feeder_session, prefix).get("pipeline_process") or {}).get("pid")
            clients = _open_clients(port, args.clients)  # before the drive, so that the queries overlap all of it
            pids = {"pipeline child": child_pid, "service (Zenoh, queries, worker)": service.pid, "this bench (clients, feeder)": os.getpid()}
            for backend_pid in _children(child_pid):  # graph mode: the back end and map stage (``slam.graph.own_process``)
                pids["graph back end"] = backend_pid
            cpu0, wall0, load0 = {k: process_cpu_s(p) for k, p in pids.items()}, time.monotonic(), os.getloadavg()[0]
            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            if args.clients:
                lat, errors, timeouts = _query_clients(clients, prefix, args.qps, args.duration, extent)
            else:  # ingest alone, for comparison
                lat, errors, timeouts = np.zeros(0), 0, 0
            feeder.join(timeout=args.duration + 30)
            time.sleep(2.0)  # the last scans drain
            cpu = {k: process_cpu_s(p) - cpu0[k] for k, p in pids.items()}
            wall, load1 = time.monotonic() - wall0, os.getloadavg()[0]
            status = _status(feeder_session, prefix)
            feeder_session.close()
        finally:
            service.send_signal(signal.SIGTERM)
            try:
                service.wait(timeout=60)
            except subprocess.TimeoutExpired:
                service.kill()
                service.wait()
            service_log.close()
            errors_logged = [line for line in (tmp / "service.log").read_text(errors="replace").splitlines() if " ERROR " in line or "Traceback" in line]

        # peer: a bare queryable replying the same bytes a service reply carries, same clients and rate
        peer_port = free_tcp_port()
        peer = open_session(loopback_session(peer_port))
        reply_bytes = store.snapshot().list_json(store.snapshot().ids[:12]).encode()
        peer_prefix = "peer/bare"
        queryable = peer.declare_queryable(f"{peer_prefix}/trees/**", lambda q: q.reply(f"{peer_prefix}/trees", reply_bytes))
        peer_lat, peer_err, peer_to = (
            _query_clients(_open_clients(peer_port, args.clients), peer_prefix, args.qps, args.peer_seconds, extent) if args.clients else (np.zeros(0), 0, 0)
        )
        queryable.undeclare()
        peer.close()

    sent = int(args.clients * int(args.duration * args.qps))
    mode = args.mode or config.slam.mode
    ring = args.ring or config.service.queues.lidar_ring
    print(f"\n{args.clients} clients x {args.qps:g} q/s for {args.duration:g} s; {len(trees)} trees served; drive: {n_scans} scans at 10 Hz; slam.mode {mode}; lidar ring {ring}; "
          f"BLAS threads {args.blas_threads or 'treeslam default (1)'}")
    service_fig = _figures("treeslam service", lat, sent, errors, timeouts)
    peer_fig = _figures("bare zenoh queryable", peer_lat, int(args.clients * int(args.peer_seconds * args.qps)), peer_err, peer_to)
    if service_fig["median_ms"] and peer_fig["median_ms"] and peer_fig["p99_ms"]:
        print(f"{'ratio service/peer':>22}: median {service_fig['median_ms'] / peer_fig['median_ms']:.2f}x, p99 {service_fig['p99_ms'] / peer_fig['p99_ms']:.2f}x")
    handled = status.get("handled", {})
    print(
        f"{'ingest':>22}: scans published={n_scans}, received={status.get('received', {}).get('lidar')}, "
        f"handled={handled.get('lidar')}, dropped={status.get('dropped_scans')}, rejected={status.get('rejected')}, "
        f"worker busy {status.get('worker_busy_s')} s; the drive was published in "
        f"{feed_seconds[0] if feed_seconds else float('nan'):.1f} s (real time: {(drive[-1][0] - drive[0][0]):.1f} s)"
    )
    latency = status.get("scan_latency_ms") or {}
    print(f"{'scan latency (ms)':>22}: " + "; ".join(f"{k} {v['median']:g} / {v['p99']:g} / {v['max']:g}" for k, v in latency.items())
          + " (median / p99 / max)")
    if errors_logged:
        print(f"{'service errors':>22}: {len(errors_logged)} lines, first: {errors_logged[0][:200]}")
    handled_scans = max(int(handled.get("lidar") or 0), 1)
    print(f"{'CPU during the drive':>22}: " + ", ".join(f"{k} {v / wall:.2f} cores" for k, v in cpu.items())
          + f" over {wall:.1f} s; the child {1e3 * cpu['pipeline child'] / handled_scans:.1f} ms CPU per handled scan"
          f" (10 Hz needs {cpu['pipeline child'] / handled_scans * 10:.2f} cores)"
          + (f", its graph back end {1e3 * cpu['graph back end'] / handled_scans:.1f} ms" if "graph back end" in cpu else "")
          + f"; load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores")
    ok = bool((service_fig["median_ms"] or not args.clients) and (not args.clients or (service_fig["median_ms"] < 10 and service_fig["p99_ms"] < 50)) and status.get("dropped_scans") == 0)
    print(f"{'targets':>22}: median < 10 ms, p99 < 50 ms, no dropped scans -> {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
