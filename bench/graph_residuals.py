"""Whitened residuals of every factor type of the back end at its estimate and at the simulator's truth.

A factor type whose residuals at the true states sit far from what its noise model claims (a mean far from 0:
a bias; a lag-1 autocorrelation far from 0: errors that are not white) is mis-modelled. The truth states: X at
the true base poses, V and B the simulator's velocity and IMU bias; the variables the simulator does not know
(landmarks L, range bias D, ICP scale S, the front end's map frames Z) are fitted with X held at the truth.

    nice -n 10 .venv/bin/python bench/graph_residuals.py --cache /tmp/hc/young.pkl \
        --variant '{"use_landmarks": false, "use_loop_closure": false}'

``--cache`` is a front-end recording of ``bench/graph_eval.py --cache``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

FREE = "ldsz"  # variables the simulator does not know: fitted with the poses at the truth


class FactorTags:
    """Records the kind of every between factor the back end builds (icp, wheel, fallback), by its keys."""

    def __init__(self, backend_module):
        self.module, self.kind, self.tags = backend_module, "", {}
        noise = backend_module.NoiseModels
        self.saved = {name: getattr(noise, name) for name in ("wheel_between", "icp_between", "fallback_between")}
        self.saved_factors = {name: getattr(backend_module, name) for name in ("between_pose_factor", "scaled_between_factor")}

    def __enter__(self):
        for name, fn in self.saved.items():
            setattr(self.module.NoiseModels, name, self._noise(name.split("_")[0], fn))
        for name, fn in self.saved_factors.items():
            setattr(self.module, name, self._factor(fn))
        return self

    def __exit__(self, *exc):
        for name, fn in self.saved.items():
            setattr(self.module.NoiseModels, name, fn)
        for name, fn in self.saved_factors.items():
            setattr(self.module, name, fn)

    def _noise(self, kind, fn):
        def wrapped(noise_self, *a, **kw):
            self.kind = kind
            return fn(noise_self, *a, **kw)
        return wrapped

    def _factor(self, fn):
        def wrapped(*a, **kw):
            factor = fn(*a, **kw)
            self.tags.setdefault(tuple(factor.keys()), []).append(self.kind)
            return factor
        return wrapped


def factor_kinds(graph, tags: dict) -> list[str]:
    """A kind per factor of ``graph``: icp, wheel, fallback, imu, trunk, drift (Z-Z), merge, prior_*, other_*."""
    import gtsam

    used: dict = {}
    kinds = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            kinds.append("")
            continue
        keys = tuple(f.keys())
        chars = "".join(chr(gtsam.Symbol(k).chr()) for k in keys)
        name = type(f).__name__
        if name == "CombinedImuFactor":
            kind = "imu"
        elif name.startswith("Prior"):
            kind = "prior_" + chars
        elif chars == "zz":
            kind = "drift"
        elif "l" in chars and name == "CustomFactor":
            kind = "trunk"
        elif chars == "ll":
            kind = "merge"
        elif keys in tags:
            n = used.get(keys, 0)
            kind = tags[keys][min(n, len(tags[keys]) - 1)]
            used[keys] = n + 1
        else:
            kind = "other_" + chars
        kinds.append(kind)
    return kinds


def truth_values(backend, sim, graph):
    """The graph's variables at the simulator's truth (X, V, B), the others fitted with X fixed."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X, Z

    stamps = np.asarray(backend._kf_stamps)
    t = stamps - sim.start_stamp
    poses = sim.trajectory.poses(t)
    velocity = sim.trajectory.kinematics(t).velocity
    i = np.clip(np.searchsorted(sim.imu.t, t), 0, len(sim.imu.t) - 1)
    values = gtsam.Values()
    for k in range(len(stamps)):
        values.insert(X(k), gtsam.Pose3(poses[k]))
        if backend.estimate.exists(V(k)):
            values.insert(V(k), velocity[k])
            values.insert(B(k), gtsam.imuBias.ConstantBias(sim.imu.accel_bias[i[k]], sim.imu.gyro_bias[i[k]]))
    free = [k for k in backend.estimate.keys() if chr(gtsam.Symbol(k).chr()) in FREE]
    fit, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in free:
        symbol = gtsam.Symbol(k)
        if chr(symbol.chr()) == "z":  # the front end's frame that puts its pose on the true one
            init.insert(k, gtsam.Pose3(poses[symbol.index()] @ np.linalg.inv(backend._kf_front[symbol.index()])))
        elif chr(symbol.chr()) == "l":
            init.insert(k, backend.estimate.atPoint2(k))
        else:
            init.insert(k, backend.estimate.atVector(k))
    fixed = set()
    for j in range(graph.size()):
        f = graph.at(j)
        if f is not None and any(chr(gtsam.Symbol(k).chr()) in FREE for k in f.keys()):
            fit.add(f)
            fixed |= {k for k in f.keys() if chr(gtsam.Symbol(k).chr()) == "x"}
    for k in fixed:
        fit.add(gtsam.NonlinearEqualityPose3(k, values.atPose3(k)))
        init.insert(k, values.atPose3(k))
    if free:
        result = gtsam.LevenbergMarquardtOptimizer(fit, init).optimize()
        for k in free:
            c = chr(gtsam.Symbol(k).chr())
            values.insert(k, result.atPose3(k) if c == "z" else result.atPoint2(k) if c == "l" else result.atVector(k))
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="front-end recording (pickle) of bench/graph_eval.py --cache")
    parser.add_argument("--variant", default="{}", help="JSON graph-config overrides")
    args = parser.parse_args()
    import graph_eval
    import slam.graph.backend as backend_module
    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector

    config, sim, pipeline, events, _, _ = graph_eval.load_or_record("", 0.0, 0, None, args.cache)
    graph_config = GraphConfig.model_validate(graph_eval.merge(config.slam.graph.model_dump(), json.loads(args.variant)))
    detector = graph_eval.CachedDetector(make_dbh_detector(config), args.cache.replace(".pkl", "-detections.pkl"))
    with FactorTags(backend_module) as tagger:
        backend, seconds = graph_eval.replay(events, graph_config, pipeline.extrinsics, detector)
    graph = backend.isam.getFactorsUnsafe()
    kinds = factor_kinds(graph, tagger.tags)
    truth = truth_values(backend, sim, graph)
    print(f"# {os.path.basename(args.cache)}: {len(backend._kf_stamps)} keyframes, back end {seconds:.0f} s, variant {args.variant}")
    print("| factor | n | chi2/dim at estimate | chi2/dim at truth | mean whitened at truth (per component) | lag-1 autocorrelation at truth |")
    print("|---|---|---|---|---|---|")
    by_kind: dict[str, list] = {}
    for i, kind in enumerate(kinds):
        if not kind or kind.startswith("prior_x"):
            continue  # the first pose's prior anchors the estimate's frame, not the truth's
        f = graph.at(i)
        noise = f.noiseModel()
        by_kind.setdefault(kind, []).append((noise.whiten(f.unwhitenedError(backend.estimate)), noise.whiten(f.unwhitenedError(truth))))
    for kind, rows in sorted(by_kind.items()):
        est = np.array([r[0] for r in rows])
        tru = np.array([r[1] for r in rows])
        dim = est.shape[1]
        lag1 = [np.corrcoef(tru[:-1, j], tru[1:, j])[0, 1] for j in range(dim)] if len(tru) > 3 and kind in ("icp", "wheel", "imu", "drift") else []
        fmt = lambda v: "[" + " ".join(f"{x:+.2f}" for x in v[:9]) + "]"  # noqa: E731
        print(f"| {kind} | {len(rows)} | {np.mean(np.sum(est ** 2, 1)) / dim:.3f} | {np.mean(np.sum(tru ** 2, 1)) / dim:.3f} "
              f"| {fmt(tru.mean(0))} | {fmt(np.asarray(lag1)) if lag1 else ''} |")


if __name__ == "__main__":
    main()
