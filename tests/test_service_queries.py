"""Tree queries over a real Zenoh loopback: exact answers for near/radius/min_dbh, errors for bad selectors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.client import TreeClient
from service.core import ServiceCore
from service.node import ZenohNode
from service.schema import validate_payload
from service.session import free_tcp_port, loopback_session
from slam.types import TreeRecord
from treeslam.config import load_config
from treeslam.errors import ServiceError

N_TREES = 60


@pytest.fixture(scope="module")
def known_trees() -> list[TreeRecord]:
    """60 trees on a jittered 5 m grid with DBH 0.10-0.60 m; a few failed fits (NaN DBH)."""
    rng = np.random.default_rng(7)
    records = []
    for i in range(N_TREES):
        x, y = 5.0 * (i % 10) + rng.uniform(-1, 1), 5.0 * (i // 10) + rng.uniform(-1, 1)
        failed = i % 13 == 0
        records.append(
            TreeRecord(
                tree_id=i,
                x=x,
                y=y,
                z_ground=0.1 * i,
                dbh_m=float("nan") if failed else rng.uniform(0.10, 0.60),
                dbh_sigma_m=float("nan") if failed else 0.01,
                status="fit_failed" if failed else "ok",
                n_observations=3 + i,
                updated_at=100.0 + i,
            )
        )
    return records


@pytest.fixture(scope="module")
def service(known_trees):
    port = free_tcp_port()
    config = load_config()
    config.service.session = loopback_session(port)
    core = ServiceCore(config, pipeline=None)
    core.publish_trees(known_trees)
    node = ZenohNode(core, subscribe_inputs=False).open()
    client = TreeClient(prefix=config.service.key_prefix, session=loopback_session(connect=[port]), timeout=5.0)
    # wait until the client's queries are routed to the service
    for _ in range(50):
        try:
            client.status()
            break
        except ServiceError:
            pass
    yield core, node, client
    client.close()
    node.close()


def _expected(records, near, radius, min_dbh=None):
    out = []
    for r in records:
        d = np.hypot(r.x - near[0], r.y - near[1])
        if d > radius:
            continue
        if min_dbh is not None and not (np.isfinite(r.dbh_m) and r.dbh_m >= min_dbh):
            continue
        out.append((d, r.tree_id))
    return [i for _, i in sorted(out)]


@pytest.mark.parametrize("near,radius,min_dbh", [((20.0, 10.0), 8.0, None), ((20.0, 10.0), 15.0, 0.30), ((0.0, 0.0), 0.5, None), ((-100.0, 0.0), 1e4, 0.55)])
def test_near_radius_min_dbh_return_exactly_the_right_trees(service, known_trees, near, radius, min_dbh):
    _, _, client = service
    trees = client.query(near=near, radius=radius, min_dbh=min_dbh)
    assert [t["id"] for t in trees] == _expected(known_trees, near, radius, min_dbh)
    for t in trees:
        validate_payload(t, "tree")
        source = known_trees[t["id"]]
        assert t["x"] == pytest.approx(source.x)
        assert (t["dbh_m"] is None) if np.isnan(source.dbh_m) else t["dbh_m"] == pytest.approx(source.dbh_m)


def test_late_joiner_gets_the_full_list_in_one_reply(service, known_trees):
    core, _, client = service
    reply = client.raw_get(f"{core.service.key_prefix}/trees/**")
    validate_payload(reply, "trees")
    assert reply["count"] == N_TREES and [t["id"] for t in reply["trees"]] == list(range(N_TREES))
    assert reply["seq"] == N_TREES  # one seq per update, the first is 1
    failed = [t for t in reply["trees"] if t["status"] == "fit_failed"]
    assert failed and all(t["dbh_m"] is None for t in failed)  # NaN is not JSON: null


def test_max_dbh_status_and_limit(service, known_trees):
    _, _, client = service
    small = client.query(max_dbh=0.2)
    assert {t["id"] for t in small} == {r.tree_id for r in known_trees if np.isfinite(r.dbh_m) and r.dbh_m <= 0.2}
    failed = client.query(status="fit_failed")
    assert {t["id"] for t in failed} == {r.tree_id for r in known_trees if r.status == "fit_failed"}
    nearest3 = client.query(near=(20.0, 10.0), limit=3)
    assert [t["id"] for t in nearest3] == _expected(known_trees, (20.0, 10.0), 1e9)[:3]


def test_single_tree_by_id(service, known_trees):
    _, _, client = service
    tree = client.tree(17)
    validate_payload(tree, "tree")
    assert tree["id"] == 17 and tree["n_observations"] == known_trees[17].n_observations
    with pytest.raises(ServiceError, match="no tree with id 999"):
        client.tree(999)


@pytest.mark.parametrize(
    "params,message",
    [
        ("near=1,2;radius=abc", "radius='abc' is not a number"),
        ("near=1,2;radius=-3", "must be >= 0"),
        ("colour=green", "unknown parameter"),
        ("near=1", "two numbers"),
        ("radius=5", "needs near"),
        ("min_dbh=0.5;max_dbh=0.2", "larger than max_dbh"),
        ("status=dead", "known statuses"),
        ("limit=0", "limit=0"),
        ("near=nan,1", "finite"),
    ],
)
def test_bad_selectors_get_an_error_reply(service, params, message):
    core, _, client = service
    selector = f"{core.service.key_prefix}/trees/**?{params}"
    replies = list(client.session.get(selector, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is None
    payload = json.loads(replies[0].err.payload.to_bytes())
    validate_payload(payload, "error")
    assert message in payload["error"]


def test_status_reply_matches_its_schema(service):
    core, node, client = service
    status = client.status()
    validate_payload(status, "status")
    assert status["trees"] == N_TREES and status["prefix"] == core.service.key_prefix
    assert status["queries"]["errors"] >= 0 and client.alive()


def test_port_in_use_is_a_clear_service_error(service):
    core, _, _ = service
    taken = core.service.session.listen
    with pytest.raises(ServiceError, match="address already in use"):
        from service.session import open_session

        open_session(loopback_session(int(taken[0].rsplit(":", 1)[1])))


def test_trees_command_prints_the_table_of_a_running_service(service, known_trees):
    import subprocess
    import sys
    from pathlib import Path

    core, _, _ = service
    port = core.service.session.listen[0].rsplit(":", 1)[1]
    treeslam = str(Path(sys.executable).with_name("treeslam"))
    args = [treeslam, "trees", "--near", "20", "10", "--radius", "15", "--min-dbh", "0.3", "--connect", f"tcp/127.0.0.1:{port}"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    expected = _expected(known_trees, (20.0, 10.0), 15.0, 0.3)
    assert lines[0].split()[:2] == ["id", "x_m"] and lines[-1] == f"{len(expected)} tree(s)"
    assert [int(line.split()[0]) for line in lines[1:-1]] == expected
    bad = subprocess.run(args[:-2] + ["--max-dbh", "0.1", "--connect", f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "min_dbh is larger than max_dbh" in bad.stderr


def test_incremental_snapshots_equal_a_full_rebuild(rng):
    from service.trees import TreeSnapshot, TreeStore, parse_tree_query

    store = TreeStore()
    for _ in range(30):  # updates of existing trees and new ids, in random order
        ids = rng.integers(0, 200, 15)
        store.apply([TreeRecord(int(i), *rng.uniform(-20, 20, 2), 0.0, float(rng.choice([np.nan, rng.uniform(0.1, 0.6)])), 0.01, str(rng.choice(["ok", "tentative"])), 1, 0.0) for i in ids])
    snap = store.snapshot()
    rebuilt = TreeSnapshot(snap.payloads)
    assert np.array_equal(snap.ids, rebuilt.ids) and np.array_equal(snap.xy, rebuilt.xy)
    assert np.array_equal(snap.dbh, rebuilt.dbh, equal_nan=True) and list(snap.status) == list(rebuilt.status)
    query = parse_tree_query({"near": "0,0", "radius": "12", "min_dbh": "0.2", "status": "ok"})
    assert snap.select(query, 1000) == rebuilt.select(query, 1000) and snap.seq == store.seq == 30 * 15
