"""Search strategies for the brake pulses, behind one calling convention.

The paper's DFP (:class:`~ecu_emulator.controller.dfp.DFPOptimiser`) and
its peers are ask/tell objects with the same constructor arguments (start,
bounds, noise) and the same snapshot (see :mod:`.base`), chosen by name as
``scipy.optimize.minimize`` dispatches its ``method=``::

    s = make_strategy("nelder_mead", start_s, bounds, noise=2e-6)

Names (:data:`STRATEGIES`):

- ``"dfp"``: the paper's Davidon-Fletcher-Powell quasi-Newton search with
  finite-difference gradients and line searches (sections 5.1-5.2);
- ``"bayes"``: Gaussian-process Bayesian optimisation run-to-run
  (Moya-Lasheras & Sagues 2020), :mod:`.bayes`;
- ``"nelder_mead"``: run-to-run simplex (Tsai, Koch & Saif 2008), :mod:`.nelder_mead`;
- ``"spsa"``: simultaneous-perturbation stochastic approximation, :mod:`.spsa`.

:data:`DEFAULT_STRATEGY` stays the paper's DFP: on
``scripts/bench_optimisers.py --injectors 20`` (seed 0) its mean
``mean_over_best`` is the lowest, 6.20 against 7.22 for Nelder-Mead, 8.84
Bayes and 12.85 SPSA (with the cliff-side probing and the incumbent rule of
the channel's DFP tuning; before them 7.29 against 7.23 for Nelder-Mead).
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import threading

from ..dfp import DFPConfig, DFPOptimiser, SearchMode, Vector
from .base import PeerConfig, PeerStrategy
from .bayes import BayesConfig, BayesStrategy
from ..monitor import LevelMonitor, MonitorConfig
from .nelder_mead import NelderMeadConfig, NelderMeadStrategy
from .spsa import SPSAConfig, SPSAStrategy

__all__ = ["DEFAULT_STRATEGY", "STRATEGIES", "BayesConfig", "LevelMonitor", "MonitorConfig",
           "NelderMeadConfig", "PeerConfig", "PeerStrategy", "SPSAConfig", "Strategy",
           "check_strategy", "libraries_ready", "make_strategy", "strategy_config"]

log = logging.getLogger(__name__)

#: name -> (class, config class). The order is the raw value of each name in
#: the CAN contract (``CMD_Strategy``, ``cng_contract.SearchStrategy``): add
#: a strategy at the end, together with its ``VAL_`` entry.
STRATEGIES: dict[str, tuple[type, type[DFPConfig] | type[PeerConfig]]] = {
    "dfp": (DFPOptimiser, DFPConfig),
    "bayes": (BayesStrategy, BayesConfig),
    "nelder_mead": (NelderMeadStrategy, NelderMeadConfig),
    "spsa": (SPSAStrategy, SPSAConfig),
}

DEFAULT_STRATEGY = "dfp"

#: Libraries a strategy builds on that take long to import (scikit-learn's
#: Gaussian processes: about 1 s here, 25 engine cycles at 3000 rpm), see
#: :func:`libraries_ready`. Not imported before a strategy needs them, so
#: that a process that never uses it does not pay for them.
SLOW_IMPORTS: dict[str, tuple[str, ...]] = {
    "bayes": ("sklearn.gaussian_process", "sklearn.gaussian_process.kernels"),
}

_loaders: dict[str, threading.Thread] = {}

#: Any of the strategy classes (they share the calling convention).
Strategy = DFPOptimiser | PeerStrategy

#: Fields every config class has, which the caller may set for any strategy.
COMMON_FIELDS = ("scale_s", "initial_step", "max_step", "noise_sigma")


def strategy_config(name: str, config=None, **common):
    """The config of strategy ``name``: ``config`` if it is of that
    strategy's type, else its defaults; ``common`` overrides any of
    :data:`COMMON_FIELDS` (e.g. the controller's ``scale_s`` for every
    strategy). ValueError for an unknown name or field."""
    cls, cfg_cls = _lookup(name)
    bad = set(common) - set(COMMON_FIELDS)
    if bad:
        raise ValueError(f"not a common strategy field: {', '.join(sorted(bad))}")
    cfg = config if isinstance(config, cfg_cls) else cfg_cls()
    common = {k: v for k, v in common.items() if v is not None}
    return dataclasses.replace(cfg, **common) if common else cfg


def make_strategy(name: str, start: Vector, bounds, noise: float | None = None,
                  mode: SearchMode = SearchMode.TWO_D, config=None, **common) -> Strategy:
    """A strategy by name: ``start`` [t_p, t_b] [s], ``bounds`` (``lo``/``hi``
    [s]), ``noise`` [W] the prior standard deviation of one measurement
    (None: the config's), ``config`` the strategy's own config (ignored when
    of another strategy's type), ``common`` overrides as
    :func:`strategy_config`."""
    cls, _ = _lookup(name)
    if noise is not None:
        common["noise_sigma"] = float(noise)
    return cls(start, bounds, strategy_config(name, config, **common), mode)


def libraries_ready(name: str) -> bool:
    """True when strategy ``name`` can be built without a slow import on the
    caller's thread (see :data:`SLOW_IMPORTS`). Otherwise its libraries are
    imported on a daemon thread, started by the first call, and this is False
    until that thread has ended. A real-time caller (the CAN node) asks this
    instead of blocking its engine cycles on an import; an import that fails
    leaves the error to the build (``make_strategy``)."""
    modules = SLOW_IMPORTS.get(check_strategy(name), ())
    loader = _loaders.get(name)
    if loader is None:
        if not modules:
            return True
        loader = _loaders[name] = threading.Thread(
            target=_import_all, args=(modules,), name=f"import-{name}", daemon=True)
        loader.start()
    return not loader.is_alive()


def _import_all(modules: tuple[str, ...]) -> None:
    try:
        for module in modules:
            importlib.import_module(module)
    except ImportError as exc:      # reported again, with its traceback, by the build
        log.error("could not import %s: %s", module, exc)


def check_strategy(name: str) -> str:
    """``name`` if it is a strategy of :data:`STRATEGIES`, else ValueError naming them."""
    _lookup(name)
    return name


def _lookup(name: str) -> tuple[type, type[DFPConfig] | type[PeerConfig]]:
    try:
        return STRATEGIES[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; choose one of "
                         f"{', '.join(sorted(STRATEGIES))}") from None
