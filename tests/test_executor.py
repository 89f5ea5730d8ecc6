"""The executor seam (``glob3r_ns.executor``): local and Ray give the same results.

The Ray tests share one local Ray runtime of 2 CPUs per module and skip when ray is not
installed (``pip install glob3r-ns[ray]``; ``make setup`` installs it).
"""

from __future__ import annotations

import functools
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.executor import LocalExecutor, TaskError
from glob3r_ns.frontends.classical import ClassicalFrontend
from glob3r_ns.mvs import MVSConfig
from glob3r_ns.pipeline import PipelineConfig, load_images, run_pipeline
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from glob3r_ns.windows import plan_windows

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _square(x: int) -> int:
    return x * x


def _slow_square(x: int) -> int:
    time.sleep(0.05 * (4 - x))  # later items finish first
    return x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is not allowed")
    return x


def _die_once(marker: str, fn, item):
    """``fn(item)``, but the first call anywhere kills its own worker process (SIGKILL)."""
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return fn(item)
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)
    raise AssertionError("unreachable")


def _raise_on_pair_of(frame: int, fn, item):
    """``fn(item)``, but a pair-verification job (items of 7 fields) of ``frame`` raises."""
    if len(item) == 7 and frame in item[:2]:
        raise RuntimeError("injected failure")
    return fn(item)


class _Faulty:
    """An executor that wraps the ``fn`` of its ``at``-th ``map`` call (every call when None: a
    fault injected into a stage's jobs) and otherwise forwards to ``inner``."""

    def __init__(self, inner, wrap, at: int | None) -> None:
        self.inner, self.wrap, self.at, self.calls = inner, wrap, at, 0
        self.stats = inner.stats

    def share(self, value):
        return self.inner.share(value)

    def map(self, fn, items, **kw):
        self.calls += 1
        if self.at is None or self.calls == self.at:
            fn = functools.partial(self.wrap, fn)
        return self.inner.map(fn, items, **kw)

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def ray_executor():
    ray = pytest.importorskip("ray")
    from glob3r_ns.executor import RayExecutor

    # this module's helpers travel by value (the workers need not import the tests package)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    for attempt in range(3):  # Ray gives its raylet 30 s to start: a loaded CI machine may need more
        try:
            ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
            break
        except Exception:  # Ray raises a bare Exception: "The current node timed out during startup"
            ray.shutdown()
            if attempt == 2:
                raise
    try:
        yield RayExecutor()
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def orbit(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("orbit")
    write_scene(render_scene(SyntheticConfig(num_images=12, width=240, height=180, seed=3)), folder)
    return folder / "images"


def _max_pose_difference(a, b) -> float:
    pa, pb = a.reconstruction.poses, b.reconstruction.poses
    assert np.array_equal(pa.registered, pb.registered)
    return float(max(np.abs(pa.R - pb.R).max(), np.abs(pa.t - pb.t).max()))


# ------------------------------------------------------------------------------ local


def test_local_map_keeps_order_and_names_the_failed_item():
    ex = LocalExecutor()
    done = []
    assert ex.map(_square, [3, 1, 2], on_done=done.append) == [9, 1, 4]
    assert done == [1, 1, 1]
    with pytest.raises(ValueError, match="three") as err:
        ex.map(_fail_on_three, [1, 3], describe=lambda x: f"item {x} (window 7)")
    assert "item 3 (window 7)" in "".join(err.value.__notes__)


def _slow_thread(x: int) -> tuple[int, int]:
    time.sleep(0.05 * (4 - x % 4))  # later items finish first
    return x * x, threading.get_ident()


def test_local_threads_keep_order_and_name_the_failed_item():
    """``threaded=True`` runs the items on the executor's threads (more than one at a time),
    results in item order, one ``on_done`` per item; a failure is raised with its note and the
    items not started are never run; without ``threaded`` everything runs in the caller's thread."""
    ex = LocalExecutor(threads=3)
    done = []
    out = ex.map(_slow_thread, range(8), on_done=done.append, threaded=True)
    assert [v for v, _ in out] == [x * x for x in range(8)] and done == [1] * 8
    assert len({t for _, t in out}) > 1 and threading.get_ident() not in {t for _, t in out}
    assert {t for _, t in ex.map(_slow_thread, range(3))} == {threading.get_ident()}
    ran = []

    def fail_then_slow(x: int) -> int:
        ran.append(x)
        if x == 0:
            raise ValueError("zero is not allowed")
        time.sleep(0.05)
        return x

    with pytest.raises(ValueError, match="zero") as err:
        ex.map(fail_then_slow, range(40), describe=lambda x: f"item {x}", threaded=True)
    assert "item 0" in "".join(err.value.__notes__)
    assert len(ran) < 40  # the pending items were cancelled
    with pytest.raises(ValueError, match="at least 1"):
        LocalExecutor(threads=0)


@pytest.mark.parametrize("threads", [1, 2])
def test_frontend_with_an_executor_equals_the_reference_path(orbit, threads):
    """Batched features (on ``threads`` threads) and pair verification (LocalExecutor) give the
    same windows as the on-demand reference path, pair cache order included (self-calibration
    reads it)."""
    images = load_images(orbit, PipelineConfig())
    plan = plan_windows(len(images), images.ordered, "auto", 8, None, 80)
    ref, fast = ClassicalFrontend(), ClassicalFrontend(executor=LocalExecutor(threads))
    keys: tuple[int, ...] = ()
    for window in plan.windows:
        a, b = ref.predict(images, window, keys), fast.predict(images, window, keys)
        assert a.keyframes == b.keyframes and len(a.matches) == len(b.matches)
        for ma, mb in zip(a.matches, b.matches, strict=True):
            assert (ma.i, ma.j) == (mb.i, mb.j)
            assert np.array_equal(ma.R_ji, mb.R_ji) and np.array_equal(ma.kp_i, mb.kp_i)
        for f in a.priors:
            assert np.array_equal(a.priors[f].K, b.priors[f].K)
        keys = tuple(sorted(set(keys) | set(a.keyframes)))
    assert list(ref._pairs) == list(fast._pairs) and not fast._ready


# ------------------------------------------------------------------------------ ray


def test_ray_map_streams_and_assembles_in_item_order(ray_executor):
    done = []
    t0 = time.perf_counter()
    out = ray_executor.map(_slow_square, [0, 1, 2, 3], on_done=done.append, batch=1)
    assert out == [0, 1, 4, 9]
    assert sum(done) == 4 and len(done) == 4  # one call per finished task
    assert time.perf_counter() - t0 < 10.0


def test_ray_task_error_names_the_item(ray_executor):
    with pytest.raises(TaskError, match=r"item 3 \(window 7\) failed: ValueError: three is not allowed"):
        ray_executor.map(_fail_on_three, [1, 2, 3], describe=lambda x: f"item {x} (window 7)")


def _local_and_ray(folder, cfg: PipelineConfig, ray_executor, label: str):
    """The same images reconstructed with the local executor and with Ray; poses equal to 1e-6."""
    images = load_images(folder, cfg)
    local = run_pipeline(images, cfg)
    remote = run_pipeline(images, cfg, executor=ray_executor)
    diff = _max_pose_difference(local, remote)
    print(f"{label}: max |pose local - pose ray| = {diff:.3g}")
    assert diff <= 1e-6
    return local, remote


def test_ray_pipeline_equals_local_on_the_synthetic_orbit(ray_executor, orbit):
    cfg = PipelineConfig(mvs=MVSConfig(num_planes=16))  # a coarse sweep keeps the test short
    local, remote = _local_and_ray(orbit, cfg, ray_executor, "synthetic orbit")
    dl, dr = local.reconstruction.dense, remote.reconstruction.dense
    assert sorted(dl.depth) == sorted(dr.depth) and dl.depth
    for i in dl.depth:  # dense depth per frame through the same executor
        np.testing.assert_allclose(dr.depth[i], dl.depth[i], rtol=1e-5, atol=1e-6)


@pytest.mark.realdata
def test_ray_pipeline_equals_local_on_strecha_entry(ray_executor):
    folder = DATA / "strecha_entry_p10" / "images"
    if not folder.is_dir():
        pytest.skip("../shared/data/strecha_entry_p10 not present")
    _local_and_ray(folder, replace(PipelineConfig(), depth=False), ray_executor, "strecha_entry_p10")


def test_a_killed_worker_is_retried_and_the_result_is_unchanged(ray_executor, orbit, tmp_path):
    """The second batch of frontend jobs kills its worker process on its first attempt; Ray
    reruns the task on another worker and the poses equal an undisturbed run's."""
    cfg = replace(PipelineConfig(), depth=False)
    images = load_images(orbit, cfg)
    clean = run_pipeline(images, cfg, executor=ray_executor)
    marker = str(tmp_path / "killed")
    faulty = _Faulty(ray_executor, functools.partial(_die_once, marker), at=2)
    hit = run_pipeline(images, cfg, executor=faulty)
    assert os.path.exists(marker)  # the kill happened
    assert _max_pose_difference(clean, hit) == 0.0


def test_a_failed_job_names_window_and_images_and_the_rerun_resumes(ray_executor, orbit, tmp_path):
    """A job that raises stops the run with the window and image names; the windows finished
    before it are in the cache, and the rerun reads them and equals an uninterrupted run."""
    cfg = PipelineConfig(window_size=6, depth=False, cache_dir=tmp_path / "cache")
    images = load_images(orbit, cfg)
    name = images.names[7]
    broken = _Faulty(ray_executor, functools.partial(_raise_on_pair_of, 7), at=None)
    with pytest.raises(TaskError) as err:
        run_pipeline(images, cfg, executor=broken)
    message = str(err.value)
    assert "window" in message and name in message and "injected failure" in message
    finished = len(list((tmp_path / "cache").glob("*.pkl")))
    assert finished >= 1
    resumed = run_pipeline(images, cfg, executor=ray_executor)
    fresh = run_pipeline(images, replace(cfg, cache_dir=None))
    assert _max_pose_difference(resumed, fresh) == 0.0


# ------------------------------------------------------------------------------ learned frontend


def _tiny_pi3x(broken: bool = False):
    import torch

    from glob3r_ns.frontends.pi3x import Pi3XFrontendConfig
    from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig
    from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig

    torch.manual_seed(0)
    backbone = (_BrokenPi3X if broken else Pi3X)(Pi3XConfig.tiny()).eval()
    head = MatchingHead(MatchingHeadConfig.tiny()).eval()
    # every pair and point kept (random weights), more keyframes than the default rule gives
    loose = {"warp_confidence": 0.0, "depth_confidence": 0.0, "min_matches": 1, "keyframe_threshold": 0.9}
    return (
        backbone,
        head,
        Pi3XFrontendConfig(device="cpu", pixel_limit=56 * 42, points_per_keyframe=32, **loose),
    )


def _pi3x_images():
    from glob3r_ns.types import ImageSet

    n = 7
    scene = render_scene(SyntheticConfig(num_images=n, width=84, height=63, supersample=1, arc_deg=20.0))
    sizes = np.array([[84, 63]] * n)
    return ImageSet(Path("."), scene.names, scene.images, sizes, np.ones(n), True, np.zeros(n, int))


try:  # a backbone whose forward pass fails, for the error test (the model code needs torch)
    from glob3r_ns.models.pi3x import Pi3X as _Pi3X

    class _BrokenPi3X(_Pi3X):
        def forward(self, x):
            raise RuntimeError("injected backbone failure")
except ImportError:  # pragma: no cover
    _BrokenPi3X = None


def _assert_same_predictions(a, b) -> None:
    assert len(a) == len(b)
    for pa, pb in zip(a, b, strict=True):
        assert pa.window == pb.window and pa.keyframes == pb.keyframes
        assert [(m.i, m.j) for m in pa.matches] == [(m.i, m.j) for m in pb.matches] and pa.matches
        for ma, mb in zip(pa.matches, pb.matches, strict=True):
            for field in ("kp_i", "kp_j", "uv_i", "uv_j", "confidence", "R_ji", "t_ji"):
                assert np.array_equal(getattr(ma, field), getattr(mb, field)), field
        for f in pa.priors:
            assert np.array_equal(pa.priors[f].depth, pb.priors[f].depth)
            assert np.array_equal(pa.priors[f].cam_from_world, pb.priors[f].cam_from_world)


def test_learned_frontend_windows_on_ray_equal_the_reference_path(ray_executor, tmp_path):
    """Pi3X windows as Ray jobs (forward passes of the next windows in flight, matching jobs
    reading the features from the object store) give exactly the windows of the in-process
    reference path, keyframes carried from window to window included; the window cache then
    answers a rerun without a single job."""
    import torch

    from glob3r_ns.frontends.pi3x import Pi3XFrontend
    from glob3r_ns.window_cache import WindowCache

    backbone, head, cfg = _tiny_pi3x()
    images = _pi3x_images()
    windows = plan_windows(len(images), True, "sequential", 4, 2, 80).windows
    assert len(windows) >= 3
    reference = Pi3XFrontend(backbone, head, cfg)
    local = []
    keys: tuple[int, ...] = ()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as a Ray worker of one CPU: float32 sums in the same order
    try:
        for w in windows:  # one window after another, as the pipeline did before predict_windows
            local.append(reference.predict(images, w, keys))
            keys = tuple(sorted(set(keys) | set(local[-1].keyframes)))
    finally:
        torch.set_num_threads(threads)
    assert any(set(p.keyframes) & set(q.keyframes) for p, q in itertools.pairwise(local))
    remote_fe = Pi3XFrontend(backbone, head, cfg, executor=ray_executor)
    tasks = ray_executor.stats.tasks
    cache = WindowCache(tmp_path / "cache", images, remote_fe.name, cfg)
    remote = list(remote_fe.predict_windows(images, windows, (), cache))
    assert ray_executor.stats.tasks - tasks == 2 * len(windows)  # a forward and a matching job each
    _assert_same_predictions(local, remote)
    cache = WindowCache(tmp_path / "cache", images, remote_fe.name, cfg)
    tasks = ray_executor.stats.tasks
    again = list(remote_fe.predict_windows(images, windows, (), cache))
    assert ray_executor.stats.tasks == tasks and cache.hits == [w.index for w in windows]
    _assert_same_predictions(local, again)


def test_a_failed_learned_frontend_job_names_its_window_and_images(ray_executor):
    from glob3r_ns.frontends.pi3x import Pi3XFrontend

    backbone, head, cfg = _tiny_pi3x(broken=True)
    images = _pi3x_images()
    windows = plan_windows(len(images), True, "sequential", 4, 2, 80).windows
    fe = Pi3XFrontend(backbone, head, cfg, executor=ray_executor)
    with pytest.raises(TaskError, match=r"Pi3X pass of window 0 \(frame_0000.*injected backbone failure"):
        list(fe.predict_windows(images, windows))
    with pytest.raises(RuntimeError, match="injected backbone failure") as err:  # the local path too
        list(Pi3XFrontend(backbone, head, cfg, executor=LocalExecutor()).predict_windows(images, windows))
    assert "Pi3X pass of window 0" in "".join(err.value.__notes__)


# ------------------------------------------------------------------------------ without ray


def test_the_core_never_imports_ray():
    code = (
        "import sys\n"
        "from glob3r_ns.executor import make_executor\n"
        "import glob3r_ns.pipeline, glob3r_ns.frontends.classical, glob3r_ns.mvs\n"
        "assert make_executor('local').map(abs, [-2, 3]) == [2, 3]\n"
        "assert 'ray' not in sys.modules, 'ray imported'\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr


def test_missing_ray_is_an_error_that_says_what_to_install(monkeypatch):
    from glob3r_ns.scripts import cli

    from glob3r_ns.executor import ExecutorUnavailable, make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ExecutorUnavailable, match=r"pip install 'glob3r-ns\[ray\]'"):
        make_executor("ray")
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name: None)
    for flag in ("--executor", "--pipeline.executor"):
        problem = cli._precheck([flag, "ray"], "--images", "--output", allow_video=False)
        assert problem is not None and "pip install 'glob3r-ns[ray]'" in problem
    assert cli._precheck(["--executor", "local"], "--images", "--output", allow_video=False) is None


def test_both_commands_take_the_executor_flags():
    import tyro
    from glob3r_ns.scripts import cli
    from glob3r_ns.scripts.process_data import ProcessGlob3r
    from glob3r_ns.scripts.reconstruct import Reconstruct

    rec = tyro.cli(Reconstruct, args=["--executor", "ray", "--ray-address", "auto"])
    assert (rec.executor, rec.ray_address) == ("ray", "auto")
    # ... and the fast option check before torch knows them (from the kept --help text)
    known = cli._snapshot_options(cli._help_snapshot("glob3r-ns-reconstruct.txt"))
    assert {"--executor", "--ray-address"} <= set(known)
    rec = tyro.cli(Reconstruct, args=["--pipeline.executor", "ray", "--pipeline.ray-num-cpus", "2"])
    assert (rec.pipeline.executor, rec.pipeline.ray_num_cpus) == ("ray", 2)
    proc = tyro.cli(
        ProcessGlob3r, args=["--data", ".", "--output-dir", "o", "--executor", "ray", "--ray-address", "auto"]
    )
    assert (proc.pipeline.executor, proc.pipeline.ray_address) == ("ray", "auto")
