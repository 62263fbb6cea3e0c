"""Studies over many independent, seeded tasks (fleets of injectors, the
calibration grid, brake-pulse landscapes) on one engine, dask.distributed
(:mod:`.engine`): serially in this process, on a LocalCluster, or on a
running cluster by address."""

from .engine import (EngineConfig, EngineError, StudyResult, TaskOutcome, engine_name, run_study,
                     task_rng, task_seed)

__all__ = ["EngineConfig", "EngineError", "StudyResult", "TaskOutcome", "engine_name",
           "run_study", "task_rng", "task_seed"]
