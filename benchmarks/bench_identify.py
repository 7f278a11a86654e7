"""Fault identification over random composite faults and the catalogue, at noise 0 and 2 mm.

For each fault (``--faults`` random composite faults drawn with ``random_fault`` from seed ``--seed``,
plus the 16 catalogue faults) a ``--steps`` buffer is collected on the true plant by the behaviour
(``random``: each valve open with probability 1/2, as the tests' fast behaviour; ``ppo``: a quickly
trained nominal PPO, sampling, through ``collect_buffer`` as the controller does), sensor noise is
added consistently to the measured levels, and :func:`~service.reuse.identification.identify` runs on
it. Printed per noise level:

- exact structure: the share of faults whose set of non-nominal (kind, tank), among the parameters the
  identification reports excited, equals the truth's among the same;
- relative error of each excited faulty magnitude (median, 90th percentile);
- share of faulty parameters flagged unidentified; share of faults explained;
- out-of-family flagged: the share of ``--out-of-family`` buffers per kind (a 0.01 m bias on one level
  sensor; one valve whose maximum opening is 0.5) reported unexplained;
- wall time per identification (median, p90).

With ``--twin`` (needs a library: ``--data-dir`` of a trained FTC_DATA_DIR) every active library policy
is rolled out deterministically on the twin (the point estimate, and ``--posterior`` samples) and on the
true plant from the same 10 seeded starts, on the catalogue faults and ``--twin-faults`` random ones at
noise 0.002; the relative gap of the mean returns is printed.

    .venv/bin/python benchmarks/bench_identify.py [--faults 100] [--noise 0,0.002] [--twin --data-dir D]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

# one BLAS/OpenMP thread unless told otherwise (set before numpy loads): the time target is per
# identification on one core
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _variable in _THREAD_VARIABLES:
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.reuse.buffer import TransitionBuffer, collect_buffer  # noqa: E402
from service.reuse.identification import (  # noqa: E402
    NOMINAL_THETA,
    PARAMETER_NAMES,
    IdentificationSettings,
    fault_to_theta,
    identify,
    measured,
    structure,
    theta_to_params,
)
from simulator.episode import MAX_EPISODE_STEPS, random_levels, wings_empty  # noqa: E402
from simulator.faults import CATALOGUE, Fault, random_fault  # noqa: E402
from simulator.plant import NOMINAL_PARAMS, PlantParams, step  # noqa: E402


def random_valve_buffer(params: PlantParams, steps: int, seed: int) -> TransitionBuffer:
    """Random valves (p = 1/2) on ``params``, episodes as the env runs them."""
    rng = np.random.default_rng(seed)
    buffer = TransitionBuffer()
    x = random_levels(rng, params.height)
    t = 0
    for _ in range(steps):
        u = (rng.random(6) < 0.5).astype(np.int8)
        out = step(x, u, params)
        after = np.array(out.levels)
        t += 1
        done = bool(wings_empty(after)) or t >= MAX_EPISODE_STEPS
        buffer.append(x, u, 0.0, after, done, 0.0, out.supplied)
        x = after
        if done:
            x, t = random_levels(rng, params.height), 0
    return buffer


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _coverage(ident, truth: np.ndarray, mask: np.ndarray) -> list[bool]:
    """Per parameter in ``mask``: the truth inside the central 90 % interval of the posterior samples."""
    low = np.percentile(ident.samples, 5, axis=0)
    high = np.percentile(ident.samples, 95, axis=0)
    tol = 1e-12
    return [bool(low[p] - tol <= truth[p] <= high[p] + tol) for p in np.flatnonzero(mask)]


def _fault_seed(position: int, fault: Fault) -> int:
    """The seed of a fault's buffer: its position among the random faults, or 10,000 + its catalogue
    index, so that a catalogue fault gets the same buffer whatever ``--faults`` is (issue 12: with
    positional seeds, runs with different ``--faults`` compared different catalogue buffers)."""
    return position if fault.index is None else 10_000 + fault.index


def run_noise(faults: list[Fault], sigma: float, args: argparse.Namespace, behaviour) -> dict:
    settings = IdentificationSettings(sensor_noise=sigma)
    exact, explained, walls, cpus, errors = 0, 0, [], [], []
    faulty_params, flagged = 0, 0
    failures, unexplained, ratios = [], [], []
    cover_faulty: list[bool] = []
    cover_excited: list[bool] = []
    for k, fault in enumerate(faults):
        i = _fault_seed(k, fault)
        buffer = measured(behaviour(fault.apply(), fault, i), sigma, seed=1000 + i)
        began, began_cpu = time.perf_counter(), time.process_time()
        ident = identify(buffer, settings=settings, seed=i)
        walls.append(time.perf_counter() - began)
        cpus.append(time.process_time() - began_cpu)
        truth = fault_to_theta(fault)
        est = np.array([ident.estimate[n] for n in PARAMETER_NAMES])
        excited = np.array([n not in ident.unidentified for n in PARAMETER_NAMES])
        if structure(est, excited) == structure(truth, excited):
            exact += 1
        else:
            failures.append(f"{fault.key} -> {ident.fault.key}")
        explained += ident.explained
        floor = ident.residuals["noise_floor"] or 0.0
        ratios.append(ident.residuals["identified"] / floor if floor > 0 else float("nan"))
        if not ident.explained:
            alternatives = ident.out_of_family.items()
            why = ", ".join(
                f"{k} {a['gain']:.0f}/{a['replay_gain']:.0f}" for k, a in alternatives if a["flagged"]
            )
            unexplained.append(f"{fault.key}: rms/floor {ratios[-1]:.3f} {why}")
        faulty = truth != NOMINAL_THETA
        faulty_params += int(faulty.sum())
        flagged += int((faulty & ~excited).sum())
        for p in np.flatnonzero(faulty & excited):
            errors.append(abs(est[p] - truth[p]) / abs(truth[p]))
        cover_faulty += _coverage(ident, truth, faulty & excited)
        cover_excited += _coverage(ident, truth, excited)
        if args.verbose:
            worst = max((errors[-k] for k in range(1, int((faulty & excited).sum()) + 1)), default=0.0)
            print(f"    {fault.key} -> {ident.fault.key} explained {ident.explained} max rel. error "
                  f"{worst:.4f} {walls[-1]:.2f} s (CPU {cpus[-1]:.2f} s)", flush=True)
    n = len(faults)
    return {
        "n": n, "exact": exact / n, "explained": explained / n,
        "err_median": _pct(errors, 50), "err_p90": _pct(errors, 90),
        "unidentified": flagged / max(faulty_params, 1),
        "wall_median": statistics.median(walls), "wall_p90": _pct(walls, 90),
        "cpu_median": statistics.median(cpus), "cpu_p90": _pct(cpus, 90), "cpu_max": max(cpus),
        "cpu_within_1s": float(np.mean(np.array(cpus) <= 1.0)),
        "wall_within_1s": float(np.mean(np.array(walls) <= 1.0)),
        "failures": failures, "unexplained": unexplained,
        "ratio_max": float(np.nanmax(ratios)) if sigma > 0 else float("nan"),
        "cover_faulty": float(np.mean(cover_faulty)) if cover_faulty else float("nan"),
        "cover_excited": float(np.mean(cover_excited)) if cover_excited else float("nan"),
    }


def noncentrality(clean: TransitionBuffer, base: Fault, sigma: float) -> float:
    """The chi-square, in units of sensor noise ``sigma``, of the best in-family fit to a noise-free
    out-of-family buffer: the mean excess any noisy copy of it shows over the true plant (the
    noncentrality of the likelihood-ratio test against the true alternative; ideal-test power at
    false-alarm rate a is about Phi(sqrt(lambda) - z_a)). The fit: the greedy search from nominal and from
    the true base fault on the noise-free windows, each refined on the ``sigma`` windows, and the base
    fault refined there."""
    from service.reuse.identification_predictor import Predictor, make_windows
    from service.reuse.identification_search import greedy, refine

    settings = IdentificationSettings()
    exact = Predictor(make_windows(clean, settings.window, settings.stride), 0.0, settings.residual_floor)
    screen = Predictor(make_windows(clean, settings.window, settings.screen_stride), 0.0,
                       settings.residual_floor)
    noisy = Predictor(make_windows(clean, settings.window, settings.stride, sigma), sigma,
                      settings.residual_floor)
    truth = fault_to_theta(base)
    costs = []
    for start in (NOMINAL_THETA.copy(), truth):
        theta, _ = greedy(exact, screen, start, settings)
        costs.append(refine(noisy, theta, list(np.flatnonzero(theta != NOMINAL_THETA)), 25)[1])
    costs.append(refine(noisy, truth, list(np.flatnonzero(truth != NOMINAL_THETA)), 25)[1])
    return float(min(costs))


def run_out_of_family(sigma: float, count: int, args: argparse.Namespace) -> dict:
    """Shares flagged per out-of-family kind: by the verdict, and by the RMS test alone; with
    ``--noncentrality`` the half-open valves' noncentralities (see :func:`noncentrality`)."""
    settings = IdentificationSettings(sensor_noise=sigma)
    flagged = {"bias": 0, "vmax": 0, "bias_rms": 0, "vmax_rms": 0}
    lambdas: list[tuple[float, bool]] = []

    def rms_flag(ident) -> bool:
        r = ident.residuals
        margin = r["noise_floor"] * (1.0 + settings.explain_margin) + settings.explain_atol
        return r["identified"] > margin

    for i in range(count):
        rng = np.random.default_rng(50_000 + i)
        base = random_fault(rng) if i % 2 else CATALOGUE[0]
        tank = int(rng.integers(6))
        clean = random_valve_buffer(base.apply(), args.steps, seed=60_000 + i)
        biased = identify(measured(clean, sigma, seed=70_000 + i, bias=(tank, 0.01)), settings=settings)
        flagged["bias"] += not biased.explained
        flagged["bias_rms"] += rms_flag(biased)
        vmax = np.ones(6)
        vmax[tank] = 0.5
        plant = base.apply(NOMINAL_PARAMS.replace(vmax=vmax))
        throttled = measured(random_valve_buffer(plant, args.steps, 80_000 + i), sigma, seed=90_000 + i)
        half_open = identify(throttled, settings=settings)
        flagged["vmax"] += not half_open.explained
        flagged["vmax_rms"] += rms_flag(half_open)
        if args.noncentrality and sigma > 0:
            clean_throttled = random_valve_buffer(plant, args.steps, 80_000 + i)
            lambdas.append((noncentrality(clean_throttled, base, sigma), not half_open.explained))
        if args.verbose:
            extra = f" noncentrality {lambdas[-1][0]:.1f}" if lambdas else ""
            print(f"    oof {i} tank {tank} base {base.key}: bias {not biased.explained} "
                  f"vmax {not half_open.explained}{extra} {half_open.out_of_family}", flush=True)
    if lambdas:
        normal = statistics.NormalDist()
        for alpha in (0.01, 0.01 / 6):
            z = normal.inv_cdf(1.0 - alpha)
            power = np.mean([normal.cdf(np.sqrt(max(lam, 0.0)) - z) for lam, _ in lambdas])
            print(f"    half-open valve: ideal-test power at false-alarm rate {alpha:.4f}: {power:.3f} "
                  f"(mean over {len(lambdas)} buffers)")
        print("    noncentralities of the missed: "
              + ", ".join(f"{lam:.1f}" for lam, hit in sorted(lambdas) if not hit)
              + " | of the flagged: " + ", ".join(f"{lam:.0f}" for lam, hit in sorted(lambdas) if hit))
    return {k: v / count for k, v in flagged.items()}


def run_twin(args: argparse.Namespace) -> None:
    from library_store.store import LibraryStore
    from service.reuse.twin import Twin, start_levels

    if args.library:
        store = LibraryStore.open(args.library, check_schema=False)
        where = args.library
    else:
        os.environ["FTC_DATA_DIR"] = args.data_dir
        store = LibraryStore.open(check_schema=False)
        where = args.data_dir
    records = store.list_policies(status="active")
    models = [store.load_policy(r.id) for r in records]
    print(f"\ntwin check: {len(models)} active policies of {where}", flush=True)
    sigma = args.twin_noise
    settings = IdentificationSettings(sensor_noise=sigma)
    rng = np.random.default_rng(args.seed + 1)
    faults = (list(CATALOGUE[1:]) if args.twin_catalogue else []) + [
        random_fault(rng) for _ in range(args.twin_faults)
    ]
    # the buffer seeds stay those of the fault's place in the full list (catalogue first), so that a
    # shard or a run without the catalogue measures the same buffers as the full run
    places = list(range(len(faults))) if args.twin_catalogue else [16 + k for k in range(len(faults))]
    shard, shards = (int(v) for v in args.twin_shard.split("/"))
    faults, places = faults[shard::shards], places[shard::shards]
    starts = start_levels(range(args.episodes))
    labels = ("point estimate", f"posterior ({args.posterior} samples)",
              f"posterior, unidentified nominal ({args.posterior})")
    gaps: dict[str, list[float]] = {label: [] for label in labels}
    worst = []
    for i, fault in zip(places, faults, strict=True):
        clean = random_valve_buffer(fault.apply(), args.steps, seed=20_000 + i)
        buffer = measured(clean, sigma, seed=30_000 + i)
        ident = identify(buffer, settings=settings, seed=i)
        posterior = ident.posterior_params(args.posterior, seed=i)
        # the same draws with the unidentified parameters at nominal: what the excited spread alone does
        unidentified = [PARAMETER_NAMES.index(n) for n in ident.unidentified]
        excited_only = []
        for plant in posterior:
            theta = fault_to_theta_of(plant)
            theta[unidentified] = NOMINAL_THETA[unidentified]
            excited_only.append(theta_to_params(theta))
        plants = [fault.apply(), ident.params, *posterior, *excited_only]
        returns = Twin(plants).returns(models, starts)  # (C, 2 + 2P, K): all plants in one roll-out
        true = returns[:, 0].mean(axis=1)
        means = (
            returns[:, 1].mean(axis=1),
            returns[:, 2 : 2 + args.posterior].mean(axis=(1, 2)),
            returns[:, 2 + args.posterior :].mean(axis=(1, 2)),
        )
        for label, mean in zip(labels, means, strict=True):
            gaps[label].extend((np.abs(mean - true) / np.abs(true)).tolist())
        gp = np.abs(means[0] - true) / np.abs(true)
        gq = np.abs(means[1] - true) / np.abs(true)
        worst.append((float(gq.max()), float(gp.max()), fault.key, len(ident.unidentified)))
        if args.verbose:
            print(f"    {fault.key}: gap max point {gp.max():.4f}, posterior {gq.max():.4f}, unidentified "
                  f"{list(ident.unidentified)}", flush=True)
    worst.sort(reverse=True)
    if args.twin_gaps:
        Path(args.twin_gaps).write_text(json.dumps({"gaps": gaps, "worst": worst, "faults": len(faults),
                                                    "policies": len(models)}))
    for label in labels:
        gaps_a = np.array(gaps[label])
        print(
            f"  {label:40s} |mean return twin - true| / true, {len(faults)} faults x {len(models)} policies: "
            f"median {np.median(gaps_a):.4f}, p90 {np.percentile(gaps_a, 90):.4f}, max {gaps_a.max():.4f}, "
            f"share within 2 %: {np.mean(gaps_a <= 0.02):.3f}"
        )
    print("  worst posterior gaps (posterior, point, fault, unidentified count):",
          "; ".join(f"{k} {g:.3f} {p:.3f} {u}" for g, p, k, u in worst[:4]))


def fault_to_theta_of(plant: PlantParams) -> np.ndarray:
    """The 18 identification parameters of a plant of the fault family."""
    return np.concatenate([plant.vmin, plant.leak, plant.pump / NOMINAL_PARAMS.pump])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faults", type=int, default=100, help="random composite faults")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", default="0,0.002", help="comma-separated sensor noise levels (m)")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--behaviour", choices=("random", "ppo"), default="random")
    parser.add_argument("--ppo-steps", type=int, default=4000, help="training of the ppo behaviour")
    parser.add_argument("--out-of-family", type=int, default=20, help="buffers per out-of-family kind")
    parser.add_argument("--twin", action="store_true", help="the twin-vs-true-plant return check")
    parser.add_argument("--data-dir", default=".ftc", help="FTC_DATA_DIR of the library (--twin)")
    parser.add_argument("--library", default="",
                        help="database URL of the library (--twin; overrides --data-dir)")
    parser.add_argument("--twin-faults", type=int, default=50)
    parser.add_argument("--twin-noise", type=float, default=0.002)
    parser.add_argument("--no-twin-catalogue", dest="twin_catalogue", action="store_false",
                        help="the twin check on the random faults only")
    parser.add_argument("--twin-shard", default="0/1",
                        help="i/n: the twin check on every n-th fault from the i-th (shards side by side)")
    parser.add_argument("--twin-gaps", default="", help="write the twin check's gaps to this JSON file")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--posterior", type=int, default=8)
    parser.add_argument("--only-twin", action="store_true")
    parser.add_argument("--only-out-of-family", action="store_true",
                        help="only the out-of-family buffers (run beside a --out-of-family 0 run)")
    parser.add_argument("--noncentrality", action="store_true",
                        help="with noise: each half-open valve's noncentrality and the ideal test's power")
    parser.add_argument("--verbose", action="store_true", help="a line per fault of the twin check")
    args = parser.parse_args()

    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores (shared machine)")
    threads = ", ".join(f"{v}={os.environ[v]}" for v in _THREAD_VARIABLES)
    print(f"niceness {os.nice(0)}, {threads}")
    if not args.only_twin:
        rng = np.random.default_rng(args.seed)
        faults = [random_fault(rng) for _ in range(args.faults)] + list(CATALOGUE[1:])
        if args.behaviour == "ppo":
            from service.rl.ppo import make_ppo
            from service.rl.vecenv import FuelTanksVecEnv

            model = make_ppo(FuelTanksVecEnv(4, seed=0), seed=0)
            model.learn(args.ppo_steps)

            def behaviour(params, fault, i):
                return collect_buffer(model, fault, steps=args.steps, seed=i)
        else:
            def behaviour(params, fault, i):
                return random_valve_buffer(params, args.steps, seed=i)
        print(
            f"{args.faults} random composite faults (seed {args.seed}) + 16 catalogue faults, "
            f"{args.steps}-step buffers, behaviour {args.behaviour}"
        )
        for sigma in (float(s) for s in args.noise.split(",")):
            if args.only_out_of_family:
                oof = run_out_of_family(sigma, args.out_of_family, args)
                print(f"noise {sigma:g} m: out-of-family flagged: bias {oof['bias']:.2f}, vmax 0.5 "
                      f"{oof['vmax']:.2f} ({args.out_of_family} each); by the RMS test alone: bias "
                      f"{oof['bias_rms']:.2f}, vmax 0.5 {oof['vmax_rms']:.2f}", flush=True)
                continue
            r = run_noise(faults, sigma, args, behaviour)
            oof = run_out_of_family(sigma, args.out_of_family, args) if args.out_of_family else {}
            print(
                f"noise {sigma:g} m: exact structure {r['exact']:.3f} | "
                f"rel. error median {r['err_median']:.4f} "
                f"p90 {r['err_p90']:.4f} | faulty parameters flagged unidentified {r['unidentified']:.3f} | "
                f"explained {r['explained']:.3f} | "
                f"out-of-family flagged: bias {oof.get('bias', float('nan')):.2f}, "
                f"vmax 0.5 {oof.get('vmax', float('nan')):.2f} ({args.out_of_family} each) | "
                f"wall median {r['wall_median']:.3f} s, p90 {r['wall_p90']:.3f} s, "
                f"share <= 1 s {r['wall_within_1s']:.3f} | "
                f"CPU median {r['cpu_median']:.3f} s, p90 {r['cpu_p90']:.3f} s, max {r['cpu_max']:.3f} s, "
                f"share <= 1 s {r['cpu_within_1s']:.3f}"
            )
            print(
                f"    out-of-family by the RMS test alone: bias {oof.get('bias_rms', float('nan')):.2f}, "
                f"vmax 0.5 {oof.get('vmax_rms', float('nan')):.2f} | "
                f"in-family max rms/floor {r['ratio_max']:.3f} | "
                f"90 % posterior interval holds the truth: faulty excited {r['cover_faulty']:.3f}, "
                f"all excited {r['cover_excited']:.3f}", flush=True
            )
            for line in r["failures"][:6]:
                print(f"    structure miss: {line}")
            for line in r["unexplained"][:6]:
                print(f"    unexplained: {line}")
    if args.twin:
        run_twin(args)
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
