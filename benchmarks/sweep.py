"""Closed-loop simulation speed.

(a) One rendered-fidelity MPC trial (default scene, t_f = 3 s, OVS): wall time
    after compilation and the real-time factor RTF = simulated s / wall s
    (target ≥ 1), with SIFT (default) and ORB front ends, and where the time goes.
(b) Ideal fidelity: 7 speeds × 2 methods × S seeds (default 32) in jitted, vmapped
    batches of ``IDEAL_CHUNK`` trials per device in order of final time, as
    ``ovs sweep --fidelity ideal`` runs them: compile time, trials per second after
    compilation, against the same trials one jitted call per trial (batch 1; a
    sample of them, extrapolated), in the same run. Variants (below) run the same
    batches interleaved with the float64 ones, batch by batch. ``--float32`` runs the same
    trials again in single precision (b'): time ratio, failures and the sweep
    table's cell means against float64. ``--image-float64`` runs them again with
    the warm re-plans' image sums in float64 (b'', ``MPCOptions(
    warm_image_precision="float64")``; the default sums them in float32), and
    compares the default against it the same way.

(c) Trials on worker processes: the default rendered sweep (``ovs sweep``: 7 speeds
    × 2 methods, 14 trials) as a user runs it, one fresh ``ovs sweep`` process per
    run, with ``--workers 1`` and ``--workers W`` (default 2), alternating, after a
    warm-up run that fills a fresh persistent compilation cache (so every run loads
    its compiled programs from it, as repeated runs do): the wall times, their ratio
    (target ≥ 1.7× on 2 cores) and whether every trial's row and tracks are
    identical between the two.

    python benchmarks/sweep.py [--seeds 32] [--skip-rendered] [--skip-ideal]
                               [--skip-workers] [--workers W] [--pairs P] [--float32]
                               [--image-float64]
                               [--devices all] [--iterations K|converge]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
from report import report

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax import perception, simulation, world  # noqa: E402
from ovs_jax.experiments.sweep import IDEAL_CHUNK, PAPER_FINAL_TIMES  # noqa: E402
from ovs_jax.simulation.ideal import compile_ideal_trials  # noqa: E402


def rendered(sc, renderer, goal, landmarks):
    print("(a) rendered trial, OVS, t_f = 3.0 s")
    for det in ("sift", "orb"):
        feats = ov.perception.describe_image(goal.bgr, detector=det, max_features=1000)
        t0 = time.perf_counter()
        simulation.run_rendered_trial(
            sc, renderer, feats, landmarks, 3.0, ov.Weights(), 0, detector=det
        )
        first = time.perf_counter() - t0
        walls, sims = [], []
        for seed in (1, 2):
            t0 = time.perf_counter()
            rec = simulation.run_rendered_trial(
                sc, renderer, feats, landmarks, 3.0, ov.Weights(), seed, detector=det
            )
            walls.append(time.perf_counter() - t0)
            sims.append(rec.times[-1])
            fail = f", failed at {rec.failure_time:.1f} s" if rec.failed else ""
        wall, sim = float(np.median(walls)), float(np.median(sims))
        print(
            f"  {det:4s}: first trial (with compilation) {first:6.1f} s; then {wall:5.2f} s wall "
            f"for {sim:.1f} s simulated -> RTF {sim / wall:4.2f} "
            f"({1e3 * wall / (sim / 0.1 + 1):.0f} ms per re-plan){fail}"
        )
    # where a re-plan's time goes (SIFT)
    view = renderer(np.array([2.0, 0.5, 2.5]), np.eye(3))
    feats = ov.perception.describe_image(goal.bgr, max_features=1000)
    n = 5
    t0 = time.perf_counter()
    for _ in range(n):
        renderer(np.array([2.0, 0.5, 2.5]), np.eye(3))
    t1 = time.perf_counter()
    for _ in range(n):
        ov.perception.describe_image(view.bgr, max_features=1000)
    t2 = time.perf_counter()
    for _ in range(n):
        ov.estimate_goal_pose(view.bgr, view.depth, feats, sc.camera, max_features=1000)
    t3 = time.perf_counter()
    print(
        f"  per re-plan: render {1e3 * (t1 - t0) / n:.0f} ms, SIFT detect+describe "
        f"{1e3 * (t2 - t1) / n:.0f} ms, whole goal pose (SIFT + match + PnP) "
        f"{1e3 * (t3 - t2) / n:.0f} ms; the plan and 50 RK4 steps are the rest"
    )


def _in_turn(names: list, j: int) -> list:
    """``names`` in the order of round ``j``: forwards on even rounds, backwards on odd."""
    return names if j % 2 == 0 else names[::-1]


def ideal(sc, landmarks, seeds: int, devices, variants: dict):
    """Run the 448-trial ideal sweep in batches, once per variant (``name -> (MPCOptions,
    single_precision)``), the variants' batches interleaved batch by batch (their order
    alternating), so that the machine's drift falls on all alike; print each one's
    figures. Returns ``name -> ((final times, methods, failed, mean and max
    ground-truth error), wall time of its batches after compilation)``."""
    tfs, methods, seed_ids = [], [], []
    for tf in PAPER_FINAL_TIMES:  # the sweep's order: one final time after another
        for m in ("ovs", "pbvs"):
            for s in range(seeds):
                tfs.append(tf)
                methods.append(m)
                seed_ids.append(s)
    weights = [ov.Weights() if m == "ovs" else ov.Weights.pbvs() for m in methods]
    b = len(tfs)
    n_dev = jax.device_count() if devices == "all" else devices
    chunk = min(b, IDEAL_CHUNK * n_dev)
    names = list(variants)
    compiled, nrs = {}, {}
    for name, (options, single_precision) in variants.items():
        nrs[name] = options.num_replans(max(tfs))
        t0 = time.perf_counter()
        compile_ideal_trials(
            sc,
            landmarks,
            chunk,
            options=options,
            devices=devices,
            num_replans=nrs[name],
            single_precision=single_precision,
        )
        compiled[name] = time.perf_counter() - t0
    failed = {n: np.zeros(b, bool) for n in names}
    avg = {n: np.full(b, np.nan) for n in names}
    worst = {n: np.full(b, np.nan) for n in names}
    batched = dict.fromkeys(names, 0.0)
    for j, lo in enumerate(range(0, b, chunk)):
        idx = list(range(lo, min(lo + chunk, b)))
        idx += [idx[-1]] * (chunk - len(idx))  # fixed shapes: one compile
        for name in _in_turn(names, j):
            options, single_precision = variants[name]
            t0 = time.perf_counter()
            trace = simulation.run_ideal_trials(
                sc,
                landmarks,
                [tfs[i] for i in idx],
                [weights[i] for i in idx],
                [seed_ids[i] for i in idx],
                options=options,
                devices=devices,
                num_replans=nrs[name],
                single_precision=single_precision,
            )
            batched[name] += time.perf_counter() - t0
            n = min(chunk, b - lo)
            failed[name][lo : lo + n] = np.asarray(trace.failed)[:n]
            err = np.asarray(trace.rows.gt_error, float)[:n]
            avg[name][lo : lo + n] = np.nanmean(err, axis=1)
            worst[name][lo : lo + n] = np.nanmax(err, axis=1)
    # one trial per call (batch 1), a sample of 6, extrapolated; float64 variants only
    pick = np.linspace(0, b - 1, 6).round().astype(int)
    single = {}
    for name in names:
        if not variants[name][1]:
            compile_ideal_trials(sc, landmarks, 1, options=variants[name][0], num_replans=nrs[name])
            single[name] = 0.0
    for j, i in enumerate(pick):
        for name in _in_turn(list(single), j):
            t0 = time.perf_counter()
            simulation.run_ideal_trials(
                sc,
                landmarks,
                [tfs[i]],
                [weights[i]],
                [seed_ids[i]],
                options=variants[name][0],
                num_replans=nrs[name],
            )
            single[name] += (time.perf_counter() - t0) / len(pick)
    methods = np.array(methods)
    out = {}
    for name in names:
        options, single_precision = variants[name]
        print(
            f"(b) ideal fidelity, {name}: {b} trials (7 speeds x 2 methods x {seeds} seeds), "
            f"devices={devices}, batches of {chunk} (in order of t_f), "
            f"realtime_iterations={options.realtime_iterations}, "
            f"warm_image_precision={options.warm_image_precision}, "
            f"{'float32 batch' if single_precision else 'x64'}"
        )
        print(f"  compilation (batch of {chunk}): {compiled[name]:.1f} s (target <= 25 s)")
        print(
            f"  batched: {batched[name]:.1f} s for {b} trials -> {b / batched[name]:.2f} "
            "trials/s (target: 448 in <= 60 s)"
        )
        if name in single:
            t1 = single[name]
            print(
                f"  one trial per call: {t1:.2f} s/trial -> {1 / t1:.2f} trials/s; "
                f"batched / single throughput = {t1 * b / batched[name]:.2f}x (target >= 4x)"
            )
        f = failed[name]
        print(
            f"  failures: OVS {f[methods == 'ovs'].sum()}/{b // 2}, "
            f"PBVS {f[methods == 'pbvs'].sum()}/{b // 2}"
        )
        out[name] = (np.array(tfs), methods, f, avg[name], worst[name]), batched[name]
    return out


def precision_check(runs, variant: str, reference: str, label: str):
    """``variant`` against ``reference`` on the same trials: failures and the sweep
    table's cell means (successful trials) of the average and maximum ground-truth
    error (the accuracy criterion: within 0.5 px, the same failures)."""
    (tfs, methods, ref_failed, ref_avg, ref_max), t_ref = runs[reference]
    (_, _, var_failed, var_avg, var_max), t_var = runs[variant]
    print(f"{label} {variant} vs {reference}, same trials: batches {t_ref / t_var:.2f}x faster")
    worst = 0.0
    for tf in PAPER_FINAL_TIMES:
        for m in ("ovs", "pbvs"):
            sel = (tfs == tf) & (methods == m)
            n_var, n_ref = var_failed[sel].sum(), ref_failed[sel].sum()
            line = f"  {m:4s} t_f {tf:.2f}: failed {n_var:2d} / {n_ref:2d}"
            for name, a_var, a_ref in (("avg", var_avg, ref_avg), ("max", var_max, ref_max)):
                ok_var, ok_ref = sel & ~var_failed, sel & ~ref_failed
                if ok_var.any() and ok_ref.any():
                    m_var, m_ref = a_var[ok_var].mean(), a_ref[ok_ref].mean()
                    d = m_var - m_ref
                    worst = max(worst, abs(d))
                    line += f" | {name} {m_var:6.1f} / {m_ref:6.1f} px ({d:+.1f})"
            print(line)
    same = bool(np.all(var_failed == ref_failed))
    print(
        f"  worst cell difference {worst:.2f} px, same failures: {same} "
        f"-> {variant} {'holds' if worst <= 0.5 and same else 'does not hold'} the accuracy "
        "criterion (within 0.5 px, same failures)"
    )


def _sweep_process(out: Path, workers: int, env: dict, extra=()) -> tuple[float, float]:
    """One ``ovs sweep`` process (default rendered sweep): its wall time and the CPU
    time of it and its workers [s]."""
    cmd = [sys.executable, "-m", "ovs_jax.cli", "sweep", "--out", str(out), "--no-progress"]
    cmd += ["--workers", str(workers), "--overwrite", *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _same_trials(a: Path, b: Path) -> tuple[int, int]:
    """``(trials compared, trials whose row or tracks differ)`` of two sweep folders."""
    rows_a = {
        (r["method"], r["t_f"], r["seed"]): r
        for r in json.loads((a / "results.json").read_text())["trials"]
    }
    rows_b = {
        (r["method"], r["t_f"], r["seed"]): r
        for r in json.loads((b / "results.json").read_text())["trials"]
    }
    differ = sum(rows_a[k] != rows_b.get(k) for k in rows_a) + len(set(rows_b) - set(rows_a))
    for track in (a / "tracks").iterdir():
        with np.load(track) as x, np.load(b / "tracks" / track.name) as y:
            same = (np.array_equal(x[f], y[f], equal_nan=x[f].dtype.kind == "f") for f in x.files)
            if x.files != y.files or not all(same):
                differ += 1
    return len(rows_a), differ


def workers(num_workers: int, pairs: int):
    cpus = len(os.sched_getaffinity(0))
    print(
        f"(c) the default rendered sweep (14 trials) in fresh `ovs sweep` processes, "
        f"--workers 1 vs --workers {num_workers}, {pairs} pair(s) alternating; {cpus} CPUs"
    )
    with tempfile.TemporaryDirectory(prefix="ovs_workers_") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp / "xla")}
        t0 = time.perf_counter()
        _sweep_process(tmp / "warm", num_workers, env, ["--tf", "3.0"])
        print(f"  warm-up (compiles once into a fresh cache): {time.perf_counter() - t0:.0f} s")
        times, cpu = {1: [], num_workers: []}, {1: [], num_workers: []}
        for i in range(pairs):
            order = (1, num_workers) if i % 2 == 0 else (num_workers, 1)
            for w in order:
                wall, used = _sweep_process(tmp / f"w{w}_{i}", w, env)
                times[w].append(wall)
                cpu[w].append(used)
                print(f"    run {i}, --workers {w}: {wall:.1f} s, {used:.1f} CPU-s", flush=True)
        serial, parallel = (float(np.median(times[w])) for w in (1, num_workers))
        busy = float(np.median(np.divide(cpu[1], times[1])))
        work = float(np.median(cpu[num_workers]))
        print(
            f"  --workers 1: {serial:.1f} s; --workers {num_workers}: {parallel:.1f} s "
            f"(medians of {pairs}) -> {serial / parallel:.2f}x (target >= 1.7x)"
        )
        print(
            f"  CPU time: the serial run keeps {busy:.2f} of {cpus} cores busy; the workers' "
            f"run needs {work:.0f} CPU-s, so on {cpus} cores it cannot take less than "
            f"{work / cpus:.0f} s: at most {serial / (work / cpus):.2f}x faster than serial"
        )
        compared, differ = 0, 0
        for i in range(pairs):
            n, d = _same_trials(tmp / f"w1_{i}", tmp / f"w{num_workers}_{i}")
            compared, differ = compared + n, differ + d
        print(
            f"  per-trial results (row and tracks), workers vs serial: {compared - differ}/"
            f"{compared} identical"
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--devices", default="1")
    ap.add_argument("--skip-rendered", action="store_true")
    ap.add_argument("--skip-ideal", action="store_true")
    ap.add_argument("--skip-workers", action="store_true")
    ap.add_argument(
        "--float32", action="store_true", help="(b'): the ideal sweep again in float32, compared"
    )
    ap.add_argument(
        "--image-float64",
        action="store_true",
        help="(b''): the ideal sweep again with the warm re-plans' image sums in float64",
    )
    ap.add_argument("--workers", type=int, default=2, help="(c): workers against 1")
    ap.add_argument("--pairs", type=int, default=1, help="(c): runs of each, alternating")
    ap.add_argument(
        "--iterations",
        default=None,
        help="real-time iterations K or 'converge' (default: MPCOptions')",
    )
    args = ap.parse_args()
    options = ov.MPCOptions()
    if args.iterations is not None:
        rti = None if args.iterations == "converge" else int(args.iterations)
        options = ov.MPCOptions(realtime_iterations=rti)
    devices = "all" if args.devices == "all" else int(args.devices)
    print(f"JAX {jax.__version__} on {jax.devices()[0].platform} x{jax.device_count()}")
    sc = ov.Scenario.default()
    renderer = world.Renderer(ov.load_scene(), sc.camera)
    goal = renderer(np.asarray(sc.goal.position), np.eye(3))
    landmarks = perception.goal_landmarks(goal.bgr, goal.depth, sc.camera, sc.goal)
    if not args.skip_rendered:
        rendered(sc, renderer, goal, landmarks)
    if not args.skip_ideal:
        variants = {"default": (options, False)}  # x64, MPCOptions' image sums
        if args.float32:
            variants["float32"] = (options, True)
        if args.image_float64:
            exact = options.replace(warm_image_precision="float64")
            variants["image-float64"] = (exact, False)
        runs = ideal(sc, landmarks, args.seeds, devices, variants)
        if args.float32:
            precision_check(runs, "float32", "default", "(b')")
        if args.image_float64:
            precision_check(runs, "default", "image-float64", "(b'')")
    if not args.skip_workers:
        workers(args.workers, args.pairs)


if __name__ == "__main__":
    with report("sweep"):
        main()
