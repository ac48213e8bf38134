"""A comparison builds each controller once per process and makes its files in worker processes (figures
after the runs, or trajectories and figures between them): the results are those of building every run's
controller afresh and writing in this process."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.compare import run_comparison, write_outputs
from experiments.controller_cache import ControllerCache, cache_key
from experiments.scenarios import SCENARIOS, run_scenario
from models import diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC


def test_the_cache_gives_back_the_idle_controller_of_the_same_settings_and_builds_for_others():
    cache, built = ControllerCache(size=2), []

    def build(tag):
        built.append(tag)
        return object()

    key_a = cache_key("nmpc", MPCConfig(horizon=10))
    assert key_a == cache_key("nmpc", MPCConfig(horizon=10))  # equal settings built apart: the same key
    assert key_a != cache_key("nmpc", MPCConfig(horizon=11))
    a, seconds = cache.checkout(key_a, lambda: build("a"))
    assert seconds >= 0 and built == ["a"]
    other, _ = cache.checkout(key_a, lambda: build("a2"))  # a is checked out: a second one is built
    assert other is not a and built == ["a", "a2"]
    cache.checkin(key_a, a)
    again, seconds = cache.checkout(key_a, lambda: build("never"))
    assert again is a and seconds == 0.0 and built == ["a", "a2"]
    cache.checkin(key_a, again)
    for tag in ("b", "c"):  # two more keys: a (the least recently used) is dropped
        key = cache_key(tag)
        cache.checkin(key, cache.checkout(key, lambda tag=tag: build(tag))[0])
    assert cache.checkout(key_a, lambda: build("a3"))[0] is not a and built[-1] == "a3"
    with pytest.raises(ValueError, match="size"):
        ControllerCache(size=0)


def test_settings_that_do_not_pickle_have_no_key_and_are_built_every_time():
    cache = ControllerCache()
    key = cache_key(lambda t: t)
    assert key is None
    first, _ = cache.checkout(key, object)
    cache.checkin(key, first)
    assert cache.checkout(key, object)[0] is not first


def test_a_reused_controller_runs_as_a_freshly_built_one():
    """Two scenarios with the same controller settings (the controller built once, reset for the second)
    against the second run with a new controller: identical records."""
    scenarios = [SCENARIOS[name] for name in ("nominal", "offset")]
    first, reused = run_comparison(scenarios, ["nmpc"], nmpc_solver="rti", duration=1.0, estimator="none")
    assert first.build_time_s > 0.0 and reused.build_time_s == 0.0  # built once
    model, ref = diff_drive(), figure_eight()
    record = run_scenario(SCENARIOS["offset"], NonlinearMPC(model, ref, SCENARIOS["offset"].mpc_config(), solver="rti"),
                          duration=1.0, estimator="none", label="nmpc")
    np.testing.assert_array_equal(record.u_command, reused.record.u_command)
    np.testing.assert_array_equal(record.state, reused.record.state)
    assert np.abs(reused.record.u_command - first.record.u_command).max() > 0  # (a different run)


def test_figures_drawn_in_worker_processes_are_the_files_drawn_here(tmp_path):
    runs = run_comparison([SCENARIOS["saturation"]], ["open_loop"], duration=1.0)
    here = write_outputs(runs, tmp_path / "here")
    there = write_outputs(runs, tmp_path / "there", jobs=2)
    assert [f.name for f in here] == [f.name for f in there]
    for a, b in zip(here, there):
        if a.suffix == ".png":
            assert a.read_bytes() == b.read_bytes(), a.name  # the same drawing, byte for byte
    manifest = json.loads((tmp_path / "there" / "manifest.json").read_text())
    assert manifest["files"] == [f.name for f in there]
    with pytest.raises(ValueError, match="jobs"):
        write_outputs(runs, tmp_path / "bad", jobs=0)


def test_files_made_between_the_runs_are_the_files_made_after_them(tmp_path):
    """run_comparison(jobs=2, prepared=...) has the workers make each scenario's trajectories and figures as
    its runs finish: every one of write_outputs (None where a figure has nothing to draw: no estimator, no
    limited state), written as given, byte for byte the files made here."""
    prepared: dict[str, bytes | None] = {}
    runs = run_comparison([SCENARIOS["saturation"], SCENARIOS["mismatch"]], ["open_loop", "lmpc"], duration=1.0,
                          jobs=2, prepared=prepared)
    kinds = ("paths", "position_error", "torques", "limited_states", "estimates")
    trajectories = {f"{r.record.scenario}_{r.record.controller}.csv" for r in runs}
    assert len(trajectories) == 5  # (mismatch: lmpc and lmpc+ekf)
    assert set(prepared) == {f"{s}_{k}.png" for s in ("saturation", "mismatch") for k in kinds} | \
        {"solve_times.png"} | trajectories
    assert sorted(k for k, v in prepared.items() if v is None) == [  # mismatch/lmpc+ekf: the only estimator
        "mismatch_limited_states.png", "saturation_estimates.png", "saturation_limited_states.png"]
    here = write_outputs(runs, tmp_path / "here")
    there = write_outputs(runs, tmp_path / "there", prepared=prepared)
    assert [f.name for f in here] == [f.name for f in there]
    for a, b in zip(here, there):
        if a.suffix in (".png", ".csv") and a.name != "summary.csv":
            assert a.read_bytes() == b.read_bytes(), a.name
    given = {**prepared, "solve_times.png": b"given", "saturation_open_loop.csv": b"given too"}
    assert [f.name for f in write_outputs(runs, tmp_path / "given", prepared=given)] == [f.name for f in here]
    assert (tmp_path / "given" / "solve_times.png").read_bytes() == b"given"  # written, not made again
    assert (tmp_path / "given" / "saturation_open_loop.csv").read_bytes() == b"given too"


def test_worker_processes_get_a_share_of_the_cores_as_blas_threads_and_the_user_setting_wins(monkeypatch):
    """worker_threads(n): a process spawned in the block sees cpu_count // n threads (at least 1) in each
    variable the user has not set, the user's own where set; after the block the environment is as before."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    from experiments.compare import THREAD_VARIABLES, worker_threads

    for name in THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    with worker_threads(2):
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            seen = {name: pool.submit(os.getenv, name).result() for name in THREAD_VARIABLES}
    assert seen == {name: "3" if name == "MKL_NUM_THREADS" else "2" for name in THREAD_VARIABLES}
    assert {name: os.environ.get(name) for name in THREAD_VARIABLES} == \
        {name: "3" if name == "MKL_NUM_THREADS" else None for name in THREAD_VARIABLES}
    with worker_threads(8):  # more workers than cores: one thread each
        assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
