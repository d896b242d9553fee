"""Crash-safe state: what a restart finds, id stability, seq continuity, a torn write."""

from __future__ import annotations

import sqlite3

import pytest

from service.core import ServiceCore
from service.state import STATE_FILE, ServiceState
from slam.types import TreeRecord
from treeslam.config import load_config


def _tree(i: int, dbh: float = 0.3) -> TreeRecord:
    return TreeRecord(tree_id=i, x=float(i), y=-float(i), z_ground=0.0, dbh_m=dbh, dbh_sigma_m=0.01, status="ok", n_observations=2, updated_at=10.0 + i)


def test_restart_keeps_trees_ids_and_seq(tmp_path):
    config = load_config()
    core = ServiceCore(config, pipeline=None, state_dir=str(tmp_path))
    core.publish_trees([_tree(i) for i in range(5)])
    core.publish_trees([_tree(2, dbh=0.35)])  # an update of tree 2: seq 6
    core.stop()

    again = ServiceCore(config, pipeline=None, state_dir=str(tmp_path))
    snapshot = again.store.snapshot()
    assert sorted(snapshot.payloads) == [0, 1, 2, 3, 4]
    assert snapshot.payloads[2]["dbh_m"] == pytest.approx(0.35) and snapshot.payloads[2]["seq"] == 6
    assert again.store.seq == 6
    # without a pipeline checkpoint the fresh pipeline's ids start past the stored ones: none is overwritten
    assert again.id_offset == 5 and not again.resumed
    published = again.publish_trees([_tree(0, dbh=0.5)])
    assert published[0]["id"] == 5 and published[0]["seq"] == 7
    assert again.store.snapshot().payloads[0]["dbh_m"] == pytest.approx(0.3)
    again.stop()


def test_an_uncommitted_transaction_leaves_the_last_commit_intact(tmp_path):
    state = ServiceState(tmp_path)
    state.commit_scan([{"id": 1, "seq": 1, "x": 0.0}], {"seq": 1})
    # a second writer dies mid-transaction (what kill -9 does): its rows never become visible
    db = sqlite3.connect(tmp_path / STATE_FILE, isolation_level=None)
    db.execute("BEGIN IMMEDIATE")
    db.execute("INSERT OR REPLACE INTO trees (id, seq, payload) VALUES (2, 2, '{\"id\": 2, \"seq\": 2}')")
    db.close()  # closed without COMMIT: rolled back
    loaded = ServiceState(tmp_path).load()
    assert [t["id"] for t in loaded.trees] == [1] and loaded.meta["seq"] == 1
    state.close()


def test_checkpoint_round_trip_and_duration(tmp_path):
    state = ServiceState(tmp_path)
    blob = {"poses": list(range(10000)), "name": "pipeline"}
    seconds = state.checkpoint(blob, stamp=12.5, meta={"seq": 3})
    assert 0 < seconds < 5
    loaded = state.load()
    assert loaded.pipeline_state == blob and loaded.meta["checkpoint_stamp"] == 12.5 and loaded.meta["checkpoint_bytes"] > 10000
    state.close()
