"""Fault identification: the identified fault, its uncertainty, excitation and the explained verdict.

Buffers come from the real plant: either a random-valve behaviour on any PlantParams (fast; it can also
fly a plant outside the fault family), or a quickly trained nominal PPO through ``collect_buffer``, as
the controller collects them (slow). Noisy buffers add the same seeded noise to each measured state,
so ``next_levels[t] == levels[t+1]`` within an episode still holds.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.reuse.buffer import TransitionBuffer, collect_buffer
from service.reuse.identification import (
    NOMINAL_THETA,
    PARAMETER_NAMES,
    Identification,
    IdentificationSettings,
    fault_to_theta,
    identify,
    measured,
    structure,
)
from simulator.episode import MAX_EPISODE_STEPS, random_levels, wings_empty
from simulator.faults import CATALOGUE, parse_fault, random_fault
from simulator.plant import NOMINAL_PARAMS, PlantParams, step
from simulator.reward import compute_reward_scalar

NOISE = 0.002


def random_valve_buffer(
    params: PlantParams, steps: int = 500, seed: int = 0, p_open: float = 0.5, closed: bool = False
) -> TransitionBuffer:
    """``steps`` transitions of the plant ``params`` under random valves (all closed with ``closed``);
    episodes reset as the env does (levels H (1 - 0.2 U), termination when a wing is empty, truncation
    at 300 steps)."""
    rng = np.random.default_rng(seed)
    buffer = TransitionBuffer()
    x = random_levels(rng, params.height)
    t = 0
    for _ in range(steps):
        u = np.zeros(6, dtype=np.int8) if closed else (rng.random(6) < p_open).astype(np.int8)
        out = step(x, u, params)
        after = np.array(out.levels)
        reward, _ = compute_reward_scalar(out.levels, u.tolist(), out.supplied, params)
        t += 1
        done = bool(wings_empty(after)) or t >= MAX_EPISODE_STEPS
        buffer.append(x, u, reward, after, done, 0.0, out.supplied)
        x = after
        if done:
            x, t = random_levels(rng, params.height), 0
    return buffer


def excited(ident: Identification) -> np.ndarray:
    return np.array([name not in ident.unidentified for name in PARAMETER_NAMES])


def estimate(ident: Identification) -> np.ndarray:
    return np.array([ident.estimate[name] for name in PARAMETER_NAMES])


def assert_identified(ident: Identification, fault: object, rel: float) -> None:
    """Same structure as ``fault`` among excited parameters; each excited faulty magnitude within
    ``rel`` (relative)."""
    truth = fault_to_theta(parse_fault(fault))
    mask = excited(ident)
    assert structure(estimate(ident), mask) == structure(truth, mask), ident.fault.key
    faulty = mask & (truth != NOMINAL_THETA)
    error = np.abs(estimate(ident)[faulty] - truth[faulty]) / np.abs(truth[faulty])
    assert np.all(error <= rel), (ident.fault.key, error)


@pytest.mark.parametrize("fault", CATALOGUE[1:], ids=lambda f: f.name)
def test_every_catalogue_fault_is_identified_exactly_without_noise(fault) -> None:
    ident = identify(random_valve_buffer(fault.apply(), seed=fault.index))
    assert ident.fault == fault  # structure and magnitudes (rounded to 5 digits) round-trip
    assert parse_fault(ident.to_dict()["fault"]) == fault
    assert ident.explained and ident.diagnosis_agrees is None
    assert ident.residuals["identified"] < 1e-9 < ident.residuals["nominal"]


@pytest.mark.parametrize("seed", [3, 5, 7, 9])
def test_random_composite_faults_are_identified_without_noise(seed: int) -> None:
    fault = random_fault(np.random.default_rng(seed))
    ident = identify(random_valve_buffer(fault.apply(), seed=seed))
    assert_identified(ident, fault, rel=0.02)
    assert ident.explained


def test_a_search_stuck_in_a_local_minimum_restarts_from_its_winner_less_one_component() -> None:
    """Without noise the greedy search kept a spurious valve_stuck[0] at 0.0003 beside this fault and
    the data were unexplained (docs/performance.md, identification); the restarts from the winner less
    each component find the fault itself."""
    rng = np.random.default_rng(0)
    fault = [random_fault(rng) for _ in range(2)][1]
    assert fault.key == "pump[1,4]@0.2937+pump[2]@0.2402+valve_stuck[5]@0.1168"
    ident = identify(random_valve_buffer(fault.apply(), seed=1), seed=1)
    assert_identified(ident, fault, rel=0.02)
    assert ident.explained, ident.residuals


@pytest.mark.slow
@pytest.mark.parametrize(("position", "key", "first_pick"), [
    # the leak of tank 3 fitted in tank 4 first, pumps 3 and 4 swapping their shares of the demand
    (55, "leak[3,5]@0.00672+pump[3,5]@0.1609+valve_stuck[3]@0.2971", "leak_4"),
    # a stuck valve of tank 1 at 0.66 for the rarely-sinking outer tank 0's
    (66, "pump[1,2]@0.4267+pump[3,5]@0.4912+valve_stuck[0,5]@0.2782", "vmin_1"),
])
def test_a_wrong_first_pick_is_left_by_a_restart_from_nominal_with_it_barred(
    position: int, key: str, first_pick: str
) -> None:
    """Round 4's two unexplained noise-0 faults of bench_identify (random faults of seed 0 at these
    positions, buffer seeded by the position): the plain greedy search keeps a wrong component far above
    the noise level; with the restarts (from nominal with that component barred, round 5) the fault is
    found exactly and the data are explained (docs/performance.md, identification round 5)."""
    from service.reuse.identification_predictor import Predictor, make_windows
    from service.reuse.identification_search import greedy

    rng = np.random.default_rng(0)
    fault = [random_fault(rng) for _ in range(position + 1)][position]
    assert fault.key == key
    buffer = random_valve_buffer(fault.apply(), seed=position)
    settings = IdentificationSettings()
    pred = Predictor(make_windows(buffer, settings.window, settings.stride), 0.0, settings.residual_floor)
    screen = Predictor(make_windows(buffer, settings.window, settings.screen_stride), 0.0,
                       settings.residual_floor)
    # the plain greedy search from nominal: the wrong component, far from the noise level
    theta, cost = greedy(pred, screen, NOMINAL_THETA.copy(), settings)
    assert theta[PARAMETER_NAMES.index(first_pick)] != NOMINAL_THETA[PARAMETER_NAMES.index(first_pick)]
    assert cost > 1e3 * pred.observations
    ident = identify(buffer, seed=position)
    assert ident.fault == fault, ident.fault.key
    assert ident.explained, ident.residuals
    assert ident.residuals["identified"] < 1e-9


@pytest.mark.parametrize("name", [
    pytest.param("leaks-2", marks=pytest.mark.xfail(
        strict=True, reason="a spurious pump_1 at 0.94 is fitted: windows that start on a tank read a few "
        "mm above empty feed the engine from it too long (docs/performance.md, identification)",
    )),
    "pumps-1", "pumps-3", "valves50-1",
])
def test_faults_are_identified_at_two_millimetre_noise(name: str) -> None:
    fault = parse_fault(name)
    buffer = measured(random_valve_buffer(fault.apply(), seed=fault.index), NOISE, seed=fault.index)
    ident = identify(buffer, settings=IdentificationSettings(sensor_noise=NOISE))
    assert_identified(ident, fault, rel=0.10)
    assert ident.explained
    assert ident.residuals["noise_floor"] == pytest.approx(NOISE * np.sqrt(2.0), rel=0.2)
    assert ident.noise_estimate == pytest.approx(NOISE, rel=0.2)


@pytest.mark.parametrize("seed", [3, 5, 7, 9])
def test_random_composite_faults_at_two_millimetre_noise_are_explained(seed: int) -> None:
    """The noise floor is calibrated: a fault of the family, fitted at 2 mm, is not flagged, and the
    structure is found."""
    fault = random_fault(np.random.default_rng(seed))
    buffer = measured(random_valve_buffer(fault.apply(), seed=seed), NOISE, seed=seed)
    ident = identify(buffer, settings=IdentificationSettings(sensor_noise=NOISE), seed=seed)
    truth = fault_to_theta(fault)
    assert structure(estimate(ident), excited(ident)) == structure(truth, excited(ident)), ident.fault.key
    assert ident.explained, ident.residuals


def test_settings_refuse_values_that_cannot_work() -> None:
    with pytest.raises(ValueError, match="sensor_noise"):
        IdentificationSettings(sensor_noise=-0.001)
    with pytest.raises(ValueError, match="floor_replays"):
        IdentificationSettings(floor_replays=0)


def test_settings_refuse_unknown_or_no_fault_kinds_and_name_the_allowed_ones() -> None:
    for kinds in (("leak", "sensor_bias"), (), "leak"):
        with pytest.raises(ValueError, match="valve_stuck, leak, pump"):
            IdentificationSettings(kinds=kinds)
    # any order and repeats are accepted and stored in the family's order
    assert IdentificationSettings(kinds=("pump", "leak", "pump")).kinds == ("leak", "pump")
    assert IdentificationSettings().kinds == ("valve_stuck", "leak", "pump")


def test_a_family_without_the_faults_kind_leaves_it_nominal_and_does_not_explain_the_data() -> None:
    """Restricted to stuck valves and pumps, a leak is neither estimated nor sampled (leak parameters
    nominal everywhere, uncertainty 0, not 'unidentified') and the family no longer explains the data;
    a diagnosed leak is dropped from the search's start and the diagnosis is contradicted."""
    fault = CATALOGUE[10]  # leak in tank 1
    buffer = random_valve_buffer(fault.apply(), seed=fault.index)
    settings = IdentificationSettings(kinds=("valve_stuck", "pump"), posterior_samples=32)
    ident = identify(buffer, diagnosis=fault, settings=settings)
    leaks = [PARAMETER_NAMES.index(f"leak_{i}") for i in range(6)]
    assert all(c.kind != "leak" for c in ident.fault.components), ident.fault.key
    assert np.all(estimate(ident)[leaks] == 0.0) and np.all(ident.samples[:, leaks] == 0.0)
    assert all(ident.uncertainty[PARAMETER_NAMES[p]] == 0.0 for p in leaks)
    assert not set(ident.unidentified) & {PARAMETER_NAMES[p] for p in leaks}
    assert ident.kinds == ("valve_stuck", "pump")
    assert not ident.explained and ident.diagnosis_agrees is False
    # the whole family explains the same buffer
    assert identify(buffer).explained


def test_a_fault_inside_a_restricted_family_is_still_identified() -> None:
    fault = CATALOGUE[5]  # valves 1 and 3 stuck at 50 %
    ident = identify(random_valve_buffer(fault.apply(), seed=fault.index),
                     settings=IdentificationSettings(kinds=("valve_stuck",)))
    assert ident.fault == fault and ident.explained
    others = [p for p, name in enumerate(PARAMETER_NAMES) if not name.startswith("vmin")]
    assert np.all(ident.samples[:, others] == NOMINAL_THETA[others])


def test_a_wrong_diagnosis_is_contradicted_and_a_right_one_confirmed() -> None:
    truth = parse_fault({"kind": "leak", "tanks": [2], "magnitude": 0.005})
    buffer = random_valve_buffer(truth.apply(), seed=11)
    wrong = identify(buffer, diagnosis=parse_fault({"kind": "leak", "tanks": [0], "magnitude": 0.005}))
    assert wrong.fault == truth and wrong.diagnosis_agrees is False
    assert wrong.residuals["diagnosis"] > 100 * max(wrong.residuals["identified"], 1e-12)
    right = identify(buffer, diagnosis=truth)
    assert right.fault == truth and right.diagnosis_agrees is True
    imprecise = identify(buffer, diagnosis={"kind": "leak", "tanks": [2], "magnitude": 0.0055})
    assert imprecise.diagnosis_agrees is True  # a 10 % off magnitude is imprecise, not wrong


def test_without_a_diagnosis_the_diagnosis_fields_are_empty() -> None:
    ident = identify(random_valve_buffer(CATALOGUE[9].apply(), seed=1))
    assert ident.diagnosis_agrees is None and ident.residuals["diagnosis"] is None
    record = ident.to_dict()
    assert record["diagnosis"] is None and "samples" not in record


@pytest.mark.parametrize("sigma", [0.0, NOISE])
def test_out_of_family_data_is_flagged_unexplained(sigma: float) -> None:
    settings = IdentificationSettings(sensor_noise=sigma)
    clean = random_valve_buffer(NOMINAL_PARAMS, seed=5)
    biased = identify(measured(clean, sigma, seed=5, bias=(1, 0.01)), settings=settings)
    assert not biased.explained
    half_open = NOMINAL_PARAMS.replace(vmax=np.array([1.0, 1.0, 0.5, 1.0, 1.0, 1.0]))
    throttled = identify(measured(random_valve_buffer(half_open, seed=6), sigma, seed=6), settings=settings)
    assert not throttled.explained
    in_family = identify(measured(random_valve_buffer(CATALOGUE[2].apply(), seed=7), sigma, seed=7),
                         settings=settings)
    assert in_family.explained


def test_a_sensor_offset_is_named_by_its_alternative_at_two_millimetre_noise() -> None:
    """The sensor-offset alternative finds the biased sensor and its offset, and flags it against the
    replays of the fitted plant; on in-family data of the same plant no alternative flags."""
    settings = IdentificationSettings(sensor_noise=NOISE)
    clean = random_valve_buffer(NOMINAL_PARAMS, seed=5)
    biased = identify(measured(clean, NOISE, seed=5, bias=(1, 0.01)), settings=settings)
    offset = biased.out_of_family["sensor_offset"]
    assert offset["flagged"] and not biased.explained
    assert offset["tank"] == 1 and offset["value"] == pytest.approx(0.01, abs=0.003)
    assert offset["gain"] > 2 * offset["replay_gain"]
    assert biased.to_dict()["out_of_family"]["sensor_offset"]["tank"] == 1
    plain = identify(measured(clean, NOISE, seed=5), settings=settings)
    assert plain.explained and not any(a["flagged"] for a in plain.out_of_family.values())
    assert set(plain.out_of_family) == {"valve_max", "sensor_offset"}
    assert identify(clean).out_of_family == {}  # zero noise: the RMS test alone decides


def test_parameters_the_buffer_did_not_excite_are_unidentified_not_guessed() -> None:
    fault = parse_fault({"kind": "valve_stuck", "tanks": [1, 4], "magnitude": 0.3})
    settings = IdentificationSettings(posterior_samples=400)
    ident = identify(random_valve_buffer(fault.apply(), seed=2, closed=True), settings=settings)
    # valves never commanded open: the stuck pair still exchanges fuel, so it is identified
    assert ident.fault == fault
    closed_all = identify(random_valve_buffer(NOMINAL_PARAMS, seed=2, closed=True), settings=settings)
    # all valves closed on the nominal plant: one stuck valve alone moves no fuel, so no single vmin is
    # excited, and each one's posterior is uniform over [0, 1]
    for tank in range(6):
        name = f"vmin_{tank}"
        assert name in closed_all.unidentified
        assert closed_all.estimate[name] == 0.0
        assert closed_all.uncertainty[name] == pytest.approx(1 / np.sqrt(12))
        column = closed_all.samples[:, PARAMETER_NAMES.index(name)]
        assert 0.0 <= column.min() and column.max() <= 1.0 and column.std() == pytest.approx(0.29, abs=0.03)
    assert closed_all.fault.is_nominal


def test_posterior_samples_concentrate_on_an_identified_leak() -> None:
    fault = CATALOGUE[10]
    buffer = measured(random_valve_buffer(fault.apply(), seed=3), NOISE, seed=3)
    ident = identify(buffer, settings=IdentificationSettings(sensor_noise=NOISE), seed=1)
    assert ident.samples.shape == (64, len(PARAMETER_NAMES))
    leak = ident.samples[:, PARAMETER_NAMES.index("leak_1")]
    assert abs(leak.mean() - 0.005) < 3 * ident.uncertainty["leak_1"] + 1e-4
    assert 0 < ident.uncertainty["leak_1"] < 0.0005
    plants = ident.posterior_params(8, seed=2)
    assert len(plants) == 8 and all(isinstance(p, PlantParams) for p in plants)
    assert all(np.any(np.isclose(leak, p.leak[1], rtol=0, atol=1e-15)) for p in plants)
    assert len({float(p.leak[1]) for p in plants}) == 8  # drawn without replacement


def test_without_noise_the_posterior_of_an_identified_pump_is_a_point() -> None:
    """Noise-free data fix a weak pump exactly, and so do the posterior samples: the conditional density
    is integrated exactly within each sub-cell (the trapezoid rule gave the sub-cell beside the sharp
    peak more mass than the peak, and the samples spread over +-12 %)."""
    fault = CATALOGUE[13]  # pumps-1, pump 1 at 10 %
    ident = identify(random_valve_buffer(fault.apply(), seed=8))
    assert ident.fault == fault
    pump = ident.samples[:, PARAMETER_NAMES.index("pump_1")]
    assert np.all(np.abs(pump - 0.1) < 1e-4), (pump.min(), pump.max())
    assert ident.uncertainty["pump_1"] < 1e-4


def test_the_posterior_leaves_out_components_the_point_estimate_left_out() -> None:
    """Nominal parameters of an identified fault stay nominal in (nearly) every posterior sample: the
    prior charges a component what the search charges, so samples carry no small spurious leaks or weak
    pumps (which shifted the sampled twin's returns by several per cent)."""
    fault = CATALOGUE[1]
    buffer = measured(random_valve_buffer(fault.apply(), seed=20_000), NOISE, seed=30_000)
    ident = identify(buffer, settings=IdentificationSettings(sensor_noise=NOISE), seed=0)
    assert structure(estimate(ident)) == structure(fault_to_theta(fault)), ident.fault.key
    nominal = (estimate(ident) == NOMINAL_THETA) & excited(ident)
    off_nominal = (ident.samples[:, nominal] != NOMINAL_THETA[nominal]).mean(axis=0)
    assert off_nominal.mean() < 0.1, dict(zip(np.array(PARAMETER_NAMES)[nominal], off_nominal, strict=True))
    for name in ("vmin_1", "vmin_4"):  # the identified components are in every sample, near the truth
        column = ident.samples[:, PARAMETER_NAMES.index(name)]
        assert np.all(column > 0) and abs(np.median(column) - 0.25) < 0.05


def test_an_empty_buffer_is_refused() -> None:
    with pytest.raises(ValueError, match="empty"):
        identify(TransitionBuffer())


# ------------------------------------------------------------------------------------------------
# As the controller collects it: a (quickly trained) nominal PPO, actions sampled
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nominal_ppo():
    from service.rl.ppo import make_ppo
    from service.rl.vecenv import FuelTanksVecEnv

    model = make_ppo(FuelTanksVecEnv(4, seed=0), seed=0)
    model.learn(2000)
    return model


@pytest.mark.slow
@pytest.mark.parametrize("spec", ["leaks-1", "pumps-4", "valves25-1", "composite"])
def test_faults_are_identified_from_a_ppo_buffer(nominal_ppo, spec: str) -> None:
    fault = random_fault(np.random.default_rng(21)) if spec == "composite" else parse_fault(spec)
    buffer = collect_buffer(nominal_ppo, fault, steps=500, seed=4)
    ident = identify(buffer)
    assert_identified(ident, fault, rel=0.02)
    assert ident.explained
    noisy = identify(measured(buffer, NOISE, seed=4), settings=IdentificationSettings(sensor_noise=NOISE))
    assert_identified(noisy, fault, rel=0.15)
    assert noisy.explained
