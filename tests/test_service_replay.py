"""``treeslam replay``: a simulated bag through the service handlers, published over real Zenoh."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from service.replay import replay_bag
from service.schema import validate_payload
from service.session import free_tcp_port, loopback_session, open_session
from treeslam.errors import InputError, OutputExistsError

DURATION_S = 3.0


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    """A short drive through the young forest, written as a ROS 2 bag by the simulator."""
    from sim.run import make_config, write_run

    out = tmp_path_factory.mktemp("sim")
    config = make_config(site="young", duration_s=DURATION_S, seed=3)
    write_run(out, config, fmt="ros2")
    return out / "sim", config


def test_subscriber_gets_tree_updates_during_a_replay(sim_bag, tmp_path):
    bag, config = sim_bag
    port = free_tcp_port()
    config = config.model_copy(deep=True)
    config.service.session = loopback_session(port)
    config.service.live_trees_interval_s = 1.0
    subscriber = open_session(loopback_session(connect=[port]))
    trees: list[dict] = []
    poses: list[dict] = []
    lock = threading.Lock()
    prefix = config.service.key_prefix

    def on_tree(sample):
        with lock:
            trees.append(json.loads(sample.payload.to_bytes()))

    subs = [
        subscriber.declare_subscriber(f"{prefix}/trees/*", on_tree),
        subscriber.declare_subscriber(f"{prefix}/pose", lambda s: poses.append(json.loads(s.payload.to_bytes()))),
    ]
    # the replay's session listens; the subscriber's session keeps retrying to connect until it is up
    result = replay_bag(bag, config, tmp_path / "out", rate=None, serve=True)
    for sub in subs:
        sub.undeclare()
    subscriber.close()

    status = result.status
    assert status["dropped_scans"] == 0 and status["handled"]["lidar"] == int(DURATION_S * 10)
    assert status["errors"] == {} and status["rejected"] == {}
    # the same outputs as `treeslam map`
    for name in ("trajectory.tum", "map.ply", "trees.csv", "config.yaml", "summary.json", "service_status.json"):
        assert (tmp_path / "out" / name).is_file(), name
    final = {t.tree_id for t in result.map_result.trees}
    assert final, "the replay mapped no tree"
    # the subscriber may join after the first poses; from then on nothing is missed, up to the last scan
    pose_seqs = [p["seq"] for p in poses]
    assert pose_seqs and pose_seqs == list(range(pose_seqs[0], pose_seqs[0] + len(pose_seqs)))
    assert pose_seqs[-1] == status["handled"]["lidar"]
    with lock:
        got = list(trees)
    assert got, "no tree update reached the subscriber"
    for tree in got:
        validate_payload(tree, "tree")
    seqs = [t["seq"] for t in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # consecutive: nothing missed on loopback
    latest = {t["id"]: t for t in got}
    assert final <= set(latest)  # every final tree was published
    for record in result.map_result.trees:
        if np.isfinite(record.dbh_m):
            assert latest[record.tree_id]["dbh_m"] == pytest.approx(record.dbh_m)
    # trees.csv shows the published ids
    import csv

    with open(tmp_path / "out" / "trees.csv") as f:
        rows = [r for r in csv.DictReader(line for line in f if not line.startswith("#"))]
    assert {int(r["tree_id"]) for r in rows} == final


def test_replay_refuses_a_used_output_folder_and_a_missing_bag(sim_bag, tmp_path):
    bag, config = sim_bag
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "trees.csv").write_text("x\n")
    with pytest.raises(OutputExistsError):
        replay_bag(bag, config, tmp_path / "used")
    with pytest.raises(InputError, match="not found"):
        replay_bag(tmp_path / "nope.bag", config, tmp_path / "fresh")
