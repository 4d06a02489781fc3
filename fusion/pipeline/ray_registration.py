"""The registrations of many drive logs on Ray: ``g2s refine LOG [LOG ...] --workers N`` / ``--ray-address ADDR``.

Registering a frame is the expensive, independent part of a refinement; the graph is cheap. So after every log's
:meth:`~fusion.pipeline.refine.RefinePipeline.open` (inputs checked, output folders checked, cache identities written)
and before its ``prepare()``, :func:`register_ahead` fills each log's registration cache (``DIR/registrations/``,
``fusion.pipeline.registration_cache``) for the keyframes not yet in it, in chunks of a few frames spread over Ray
actors. Each actor (:class:`RegistrationWorker`, one CPU, one torch thread) loads the model once and opens each log
and the map itself; a frame goes through :func:`fusion.pipeline.refine.register_frame`, the one code path of a
single-process run, so the driver's ``prepare()`` then reads every registration from the cache and the results
are those of a single-process run.

Faults: an actor killed mid-chunk is restarted and its chunk retried (``max_restarts=-1``, ``max_task_retries=-1``);
the cache is checked frame by frame, so no frame is registered twice, and an interrupted driver resumes from the
cache when the same command runs again. Ray is an optional extra (``pip install -e ".[ray]"``), imported here only
when asked for: without it the registrations run in the driver's one process.
"""

from __future__ import annotations

import logging
import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fusion.pipeline import registration_cache as cache
from sequences.errors import DataError

if TYPE_CHECKING:
    from fusion.pipeline.refine import RefineConfig, RefineInputs, RefinePipeline
    from localizer.area_features import AreaFeatures
    from localizer.registration import Localizer
    from sequences.ros_bag import RosBagOptions

log = logging.getLogger(__name__)
Progress = Callable[[str, int, int], None]

CHUNK_FRAMES = 4  # frames a Ray task registers: a killed worker's retry redoes at most this many (fewer: the cache)
IN_FLIGHT_PER_WORKER = 2  # tasks queued on each actor, so it never waits for the driver between chunks
OPENED_LOGS_PER_WORKER = 4  # logs (with their map and per-area features) an actor keeps open; chunks come log by log
PROGRESS_STEP = "register on ray"
NO_RAY = 'ray is not installed: registering in this one process; to spread the registrations over workers: pip install -e ".[ray]"'


def ray_available() -> bool:
    """Whether Ray can be imported here."""
    return _import_ray() is not None


def distributed(workers: int | None, ray_address: str | None) -> bool:
    """Whether a run with these options registers on Ray: more than one worker, or a cluster to join."""
    return ray_address is not None or (workers is not None and workers > 1)


def _import_ray():
    try:
        import ray
    except ImportError:
        return None
    return ray


@dataclass(frozen=True)
class RegistrationJob:
    """What a worker needs to open one log as the driver did (absolute paths: a cluster's nodes share a file system)."""

    log_dir: str
    map_path: str
    checkpoint: str
    config: RefineConfig
    bag: RosBagOptions | None
    out: str  # the log's output folder, whose registrations/ the worker fills


@dataclass(frozen=True)
class RayPass:
    """What :func:`register_ahead` did."""

    where: str  # the cluster, in words
    workers: int
    registered: int  # frames registered (the others were cached)
    seconds: float  # wall time of the whole pass: starting (or joining) the cluster, the workers' start-up, a local one's shutdown
    worker_cpu_s: float  # CPU seconds the workers spent registering (what a frame costs a core: worker_cpu_s / registered)


@dataclass(frozen=True)
class Chunk:
    job: int  # index into the jobs
    frames: tuple[int, ...]


class RegistrationWorker:
    """A Ray actor (``ray::RegistrationWorker``): the model loaded once, each (log, map) opened once, chunks of
    frames registered into their log's cache (frames already there are skipped)."""

    def __init__(self) -> None:
        _one_thread()
        self._localizers: dict[tuple[str, str | None], Localizer] = {}
        self._opened: OrderedDict[RegistrationJob, tuple[RefineInputs, AreaFeatures | None]] = OrderedDict()

    def register(self, job: RegistrationJob, frames: tuple[int, ...]) -> tuple[list[int], float]:
        """Register ``frames`` of ``job``'s log into its cache; -> the frames registered now (the others were cached) and
        the CPU seconds this process spent on them (what a frame costs a core, whatever else the machine runs)."""
        from fusion.pipeline.refine import register_frame

        inputs, area = self._open(job)
        outside = sorted(set(frames) - set(inputs.keyframes))
        if outside:
            raise DataError(
                job.log_dir,
                f"a Ray worker on {os.uname().nodename} sees other keyframes than the driver ({outside[:5]}): "
                "do the nodes share one file system?",
            )
        registered, cpu_s = [], 0.0
        for i in frames:
            path = cache.cache_path(Path(job.out), i)
            if cache.load_cached(path) is not None:  # a retried chunk, or another run, got there first
                continue
            started = time.process_time()
            cache.save_registration(path, register_frame(inputs, i, area))
            cpu_s += time.process_time() - started
            registered.append(i)
        return registered, cpu_s

    def _open(self, job: RegistrationJob) -> tuple[RefineInputs, AreaFeatures | None]:
        from fusion.pipeline.refine import open_inputs, satellite_area_features
        from localizer.registration import Localizer

        if job in self._opened:
            self._opened.move_to_end(job)
            return self._opened[job]
        key = (job.checkpoint, job.config.heading)
        if key not in self._localizers:
            self._localizers[key] = Localizer.from_checkpoint(Path(job.checkpoint), heading=job.config.heading)
        inputs = open_inputs(Path(job.log_dir), Path(job.map_path), Path(job.checkpoint), job.config, job.bag, self._localizers[key])
        self._opened[job] = (inputs, satellite_area_features(inputs, job.config))
        while len(self._opened) > OPENED_LOGS_PER_WORKER:
            self._opened.popitem(last=False)
        return self._opened[job]


def _one_thread() -> None:
    """One compute thread per actor (each holds one CPU): N actors use N cores, as N single-threaded processes would."""
    import cv2
    import torch

    from localizer.allocator import tune_from_environment

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    tune_from_environment()  # what the g2s command does at start (G2S_MALLOC_TUNING=0: off)


def pending_frames(out: Path, keyframes: list[int]) -> list[int]:
    """The keyframes whose registration is not in ``out``'s cache (a file there that does not read, which the atomic
    writes leave only on a damaged disk, is registered again by the driver's ``prepare()``)."""
    return [i for i in keyframes if not cache.cache_path(out, i).is_file()]


def _job(pipeline: RefinePipeline) -> RegistrationJob:
    p = pipeline
    return RegistrationJob(
        str(p.log_dir.resolve()), str(p.map_path.resolve()), str(p.inputs.checkpoint.resolve()), p.config, p.bag, str(p.out.resolve())
    )


def chunks(pending: list[list[int]], chunk_frames: int = CHUNK_FRAMES) -> list[Chunk]:
    """Each log's pending frames cut into chunks of at most ``chunk_frames``, log by log."""
    return [Chunk(k, tuple(frames[s : s + chunk_frames])) for k, frames in enumerate(pending) for s in range(0, len(frames), chunk_frames)]


def register_ahead(
    pipelines: list[RefinePipeline],
    workers: int | None,
    ray_address: str | None,
    progress: Progress | None = None,
    chunk_frames: int | None = None,
) -> RayPass | None:
    """Fill every opened pipeline's registration cache on Ray: a local cluster (``ray.init(num_cpus=workers)``), or
    the one at ``ray_address`` with ``workers`` actors (None: one per CPU); ``chunk_frames`` a task (None:
    ``CHUNK_FRAMES``). Sets each pipeline's ``registered_ahead``; -> what the pass did. Nothing (None) unless
    :func:`distributed`; without Ray, a warning and nothing (the pipelines then register in this process)."""
    if not distributed(workers, ray_address):
        return None
    if workers is not None and workers < 1:
        raise ValueError(f"workers: {workers}; expected an integer >= 1")
    ray = _import_ray()
    if ray is None:
        log.warning(NO_RAY)
        return None
    chunk_frames = chunk_frames or CHUNK_FRAMES
    pending = [pending_frames(p.out, p.inputs.keyframes) for p in pipelines]
    todo = chunks(pending, chunk_frames)
    if not todo:
        log.info("every registration of the %s is cached: nothing to register on Ray", _count(len(pipelines), "log"))
        return None
    total = sum(len(c.frames) for c in todo)
    started = time.monotonic()
    where, connected_here = _connect(ray, workers, ray_address)
    cpus = int(ray.cluster_resources().get("CPU", 0))
    n = min(workers or max(cpus, 1), len(todo))
    log.info(
        "registering %s of %s on %s: %d CPUs, %s, chunks of %d frames",
        _count(total, "frame"),
        _count(len(pipelines), "log"),
        where,
        cpus,
        _count(n, "worker"),
        chunk_frames,
    )
    if progress is not None:
        progress(PROGRESS_STEP, 0, total)
    try:
        cpu_s = _run_chunks(ray, [_job(p) for p in pipelines], todo, n, progress, total)
    finally:
        if connected_here:
            ray.shutdown()  # a local cluster stops; a joined one stays up
    seconds = time.monotonic() - started
    for p, frames in zip(pipelines, pending):
        p.registered_ahead = sum(1 for i in frames if cache.cache_path(p.out, i).is_file())
    made = sum(p.registered_ahead for p in pipelines)
    per_frame = f"; a worker's CPU time: {1000 * cpu_s / made:.0f} ms a frame" if made else ""
    log.info(
        "registered %s on Ray in %.1f s (%.2f frames/s, start-up included%s)",
        _count(made, "frame"),
        seconds,
        made / max(seconds, 1e-9),
        per_frame,
    )
    return RayPass(where, n, made, seconds, cpu_s)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _connect(ray, workers: int | None, ray_address: str | None) -> tuple[str, bool]:
    """Join or start the cluster: -> (where it runs, in words; whether this call connected, so shuts down)."""
    if ray.is_initialized():  # the caller's own cluster (a notebook, a test)
        return f"the Ray cluster this process had joined ({ray.get_runtime_context().gcs_address})", False
    if ray_address is None:
        ray.init(num_cpus=workers)
        return f"Ray's local cluster (ray.init(num_cpus={workers}))", True
    ray.init(address=ray_address)
    return f"the Ray cluster at {ray_address}", True


def _run_chunks(ray, jobs: list[RegistrationJob], todo: list[Chunk], n: int, progress: Progress | None, total: int) -> float:
    """Every chunk through ``n`` actors, ``IN_FLIGHT_PER_WORKER`` queued on each; a worker's error raised here as itself.
    -> the CPU seconds the workers' registrations took (those of a killed attempt are lost with it)."""
    from ray.exceptions import RayActorError, RayTaskError

    worker = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)(RegistrationWorker)
    actors = [worker.remote() for _ in range(n)]
    queue: deque[Chunk] = deque(todo)
    in_flight: dict[Any, tuple[int, Chunk]] = {}

    def submit(a: int) -> None:
        if queue:
            chunk = queue.popleft()
            in_flight[actors[a].register.remote(jobs[chunk.job], chunk.frames)] = (a, chunk)

    try:
        for _ in range(IN_FLIGHT_PER_WORKER):
            for a in range(n):
                submit(a)
        done, cpu_s = 0, 0.0
        while in_flight:
            (ref,), _ = ray.wait(list(in_flight), num_returns=1)
            a, chunk = in_flight.pop(ref)
            try:
                cpu_s += ray.get(ref)[1]
            except RayTaskError as e:  # the worker's own exception (a DataError naming the file): as it was raised there
                cause = getattr(e, "cause", None)
                raise (cause if isinstance(cause, Exception) else e) from e
            except RayActorError as e:  # restarts are unlimited: only a cluster that cannot place the actor again gets here
                raise ConnectionError(
                    f"a Ray worker was lost for good ({type(e).__name__}); the registrations made are cached: "
                    "run the same command to resume"
                ) from e
            done += len(chunk.frames)
            if progress is not None:
                progress(PROGRESS_STEP, done, total)
            submit(a)
        return cpu_s
    finally:
        for actor in actors:
            ray.kill(actor)
