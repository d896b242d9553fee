"""One BLAS thread per process (``treeslam.blas``), unless the user chose a count.

The points: a pipeline's process and every child interpreter (the service's pipeline, the graph back end) run
numpy's and scipy's OpenBLAS on one thread, whose idle siblings would otherwise spin on a core; and a user who sets
``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` keeps their count, in the process and in its children.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from treeslam import blas

_NO_USER_CHOICE = {k: v for k, v in os.environ.items() if k not in blas.USER_VARIABLES}

_PROBE = (
    "import json; from slam.pipeline import Pipeline; from treeslam.config import load_config; "
    "from threadpoolctl import threadpool_info; Pipeline(load_config(None, overrides={'slam': {'mode': 'icp'}})); "
    "print(json.dumps([(i['filepath'], i['num_threads']) for i in threadpool_info() if i['user_api'] == 'blas']))"
)


def _blas_threads_after_a_pipeline(env: dict[str, str]) -> list[tuple[str, int]]:
    """(library, threads) of every BLAS a fresh interpreter has loaded once it built a Pipeline."""
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_a_pipeline_runs_numpys_and_scipys_blas_on_one_thread():
    libraries = _blas_threads_after_a_pipeline(_NO_USER_CHOICE)
    assert len(libraries) >= 2, libraries  # numpy's OpenBLAS and scipy's: both loaded, both limited
    assert all(threads == 1 for _, threads in libraries), libraries


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS caps its threads at the core count")
def test_a_user_who_sets_the_thread_count_keeps_it():
    libraries = _blas_threads_after_a_pipeline({**_NO_USER_CHOICE, "OPENBLAS_NUM_THREADS": "2"})
    assert libraries and all(threads == 2 for _, threads in libraries), libraries


@pytest.mark.parametrize("environ, expected", [
    ({}, "1"),
    ({"OPENBLAS_NUM_THREADS": "4"}, "4"),
    ({"OMP_NUM_THREADS": "2"}, None),  # OpenBLAS reads OMP_NUM_THREADS itself: not overridden by ours
    ({"OPENBLAS_NUM_THREADS": ""}, "1"),  # set but empty is no choice
])
def test_child_environment_adds_one_thread_only_where_the_user_chose_none(environ, expected):
    env = blas.child_environment({"PATH": "/usr/bin", **environ})
    assert env.get("OPENBLAS_NUM_THREADS") == expected
    assert env["PATH"] == "/usr/bin" and all(env[k] == v for k, v in environ.items() if v)


@pytest.mark.parametrize("threads, expected", [(None, None), (2, "2")])
def test_a_benchmarks_peer_environment_replaces_the_users_choice(threads, expected):
    env = blas.environment_with_threads(threads, {"PATH": "/usr/bin", "OMP_NUM_THREADS": "3", "OPENBLAS_NUM_THREADS": "3"})
    assert env == {"PATH": "/usr/bin", **({"OPENBLAS_NUM_THREADS": expected} if expected else {})}


def test_limit_blas_threads_leaves_a_users_choice_alone(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert blas.limit_blas_threads() is False


def test_the_graph_back_ends_process_gets_one_blas_thread(monkeypatch):
    from sim.run import make_config
    from slam.graph.remote import RemoteBackend

    for name in blas.USER_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    backend = RemoteBackend(make_config(site="young", duration_s=1.0))
    try:
        with open(f"/proc/{backend.pid}/environ", "rb") as f:
            environ = dict(item.split(b"=", 1) for item in f.read().split(b"\0") if b"=" in item)
    finally:
        backend.close()
    assert environ.get(b"OPENBLAS_NUM_THREADS") == b"1"
