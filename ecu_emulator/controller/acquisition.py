"""Acquisition: the ECU's A/D converters (paper sections 3.1 and 6, Fig. 10).

The paper's FPGA board acquires, at 100 kHz, the four injector coil currents,
the four coil temperatures, the battery voltage and the gas pressure through
Sigma-delta converters. Everything the controller knows about an injection
event passes through this module: it turns the plant's true signals into
quantised, noisy, slightly mis-calibrated ADC readings. The controller never
sees the plant's lift or flux.

Model of one channel (:class:`AdcChannelSpec`):

    reading = clip(quantise(gain * x + offset + noise), full scale)

with a fixed per-channel ``gain`` error and ``offset`` drawn once from the
channel's own seeded generator (calibration residuals of one board), fresh
white Gaussian ``noise`` per sample, and mid-tread quantisation to the LSB of
an ``bits``-bit converter over ``[lo, hi]``. Readings at or beyond the full
scale are clipped (an overloaded converter saturates) and counted.

Sampling: the Sigma-delta decimation filter's output is taken as the value
at the sample instant (its group delay of a few samples is constant and
known on a real board, so it is compensated there and not modelled here).
The sample instants are the plant trace's, 100 kHz (``SAMPLE_RATE_HZ``).

The quantisation is compiled (``_acquisition_kernel.py``); each channel's
noise comes in one draw per event, the record's samples first and then the
idle coil's pre-trigger samples (the order of the seeded streams since the
first version, so recorded runs stay the same).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..plant.simulate import SAMPLE_RATE_HZ, Trace
from . import _acquisition_kernel as _k

__all__ = ["AcquisitionConfig", "AdcChannel", "AdcChannelSpec", "Acquisition",
           "SampledEvent"]


@dataclass(frozen=True)
class AdcChannelSpec:
    """One converter channel.

    ``lo``/``hi``: full scale in the channel's unit; ``bits``: resolution;
    ``noise_rms``: white noise per sample (channel unit, RMS); ``offset_rms``
    and ``gain_error_rms`` [1]: spread of the fixed calibration residuals
    (each board's channel draws its own once). ``source`` says where the
    numbers come from.
    """

    name: str
    unit: str
    lo: float
    hi: float
    bits: int = 16
    noise_rms: float = 0.0
    offset_rms: float = 0.0
    gain_error_rms: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        if not self.hi > self.lo:
            raise ValueError(f"ADC channel {self.name}: hi must exceed lo")
        if not 1 <= self.bits <= 32:
            raise ValueError(f"ADC channel {self.name}: bits must be in [1, 32]")
        for name in ("noise_rms", "offset_rms", "gain_error_rms"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ADC channel {self.name}: {name} must be >= 0")

    @property
    def lsb(self) -> float:
        """Quantisation step in the channel's unit."""
        return (self.hi - self.lo) / 2 ** self.bits


def _coil_current() -> AdcChannelSpec:
    return AdcChannelSpec(
        "coil_current", "A", -5.0, 5.0, 16, noise_rms=0.5e-3, offset_rms=0.5e-3,
        gain_error_rms=2e-3,
        source="assumption: shunt + isolated Sigma-delta modulator (16 bit, +-5 A covers the "
               "3 A peak at 16 V); 0.5 mA RMS noise (~3 LSB, SNR ~74 dB: shunt amplifier and "
               "switching pick-up), residual offset 0.5 mA and gain 0.2 % after end-of-line "
               "calibration")


def _coil_voltage() -> AdcChannelSpec:
    return AdcChannelSpec(
        "coil_voltage", "V", -80.0, 80.0, 16, noise_rms=10e-3, offset_rms=10e-3,
        gain_error_rms=2e-3,
        source="assumption: differential divider across the coil, +-80 V covers the 48 V clamp; "
               "10 mV RMS noise (an isolated Sigma-delta modulator with ~80 dB SNR gives ~6 mV "
               "over this range, plus switching pick-up), residual offset 10 mV, gain 0.2 %")


def _supply_voltage() -> AdcChannelSpec:
    return AdcChannelSpec(
        "supply_voltage", "V", 0.0, 32.0, 16, noise_rms=10e-3, offset_rms=5e-3,
        gain_error_rms=1e-3,
        source="assumption: battery divider 0-32 V (a 24 V jump start stays in range); "
               "10 mV RMS, offset 5 mV, gain 0.1 %")


def _gas_pressure() -> AdcChannelSpec:
    return AdcChannelSpec(
        "gas_pressure", "bar", 0.0, 20.0, 16, noise_rms=0.02, offset_rms=0.01,
        gain_error_rms=2e-3,
        source="assumption: rail pressure sensor 0-20 bar (the paper's 8 bar set point "
               "mid-range), 0.02 bar RMS (sensor noise dominates the ADC)")


def _coil_temperature() -> AdcChannelSpec:
    return AdcChannelSpec(
        "coil_temperature", "degC", -40.0, 200.0, 16, noise_rms=0.5, offset_rms=1.0,
        source="assumption: thermistor at the injector body, -40..200 degC, 0.5 K RMS, "
               "1 K offset. Informational: the controller uses the Eq. 14 estimate")


@dataclass(frozen=True)
class AcquisitionConfig:
    """The board's converters and rate (section 6: acquisition at 100 kHz).

    ``noise``: False makes every channel ideal (no noise, offset or gain
    error; quantisation stays), for tests of the controller's logic.
    ``n_pretrigger``: samples of the idle coil taken before each switch-on
    (0.5 ms at 100 kHz; the coil is de-energised for most of the 40 ms
    cycle), from which the controller removes the channels' offsets, as
    injector drivers auto-zero their current-sense amplifiers.
    """

    sample_rate_hz: float = SAMPLE_RATE_HZ
    n_pretrigger: int = 50
    coil_current: AdcChannelSpec = field(default_factory=_coil_current)
    coil_voltage: AdcChannelSpec = field(default_factory=_coil_voltage)
    supply_voltage: AdcChannelSpec = field(default_factory=_supply_voltage)
    gas_pressure: AdcChannelSpec = field(default_factory=_gas_pressure)
    coil_temperature: AdcChannelSpec = field(default_factory=_coil_temperature)
    noise: bool = True

    def __post_init__(self) -> None:
        if not self.sample_rate_hz > 0:
            raise ValueError("sample_rate_hz must be > 0")
        if self.n_pretrigger < 0:
            raise ValueError("n_pretrigger must be >= 0")


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


class AdcChannel:
    """One converter with its own generator and fixed calibration residuals."""

    def __init__(self, spec: AdcChannelSpec, rng: np.random.Generator, noisy: bool = True) -> None:
        self.spec = spec
        self._rng = rng
        self._noisy = noisy
        # Calibration residuals are properties of this board: drawn once.
        self.offset = float(rng.normal(0.0, spec.offset_rms)) if noisy else 0.0
        self.gain = float(1.0 + rng.normal(0.0, spec.gain_error_rms)) if noisy else 1.0
        self.n_clipped = 0

    def _noise(self, n: int) -> np.ndarray:
        """The next ``n`` noise samples of this channel (empty when ideal)."""
        if self._noisy and self.spec.noise_rms > 0:
            return self._rng.normal(0.0, self.spec.noise_rms, size=n)
        return _EMPTY

    def _quantise(self, x: np.ndarray, noise: np.ndarray, noise_at: int) -> np.ndarray:
        s = self.spec
        out = np.empty(x.size)
        self.n_clipped += _k.quantise(x, self.gain, self.offset, noise, noise_at, s.lo, s.lsb,
                                      s.hi - s.lsb, out)
        return out

    def convert(self, x: np.ndarray | float) -> np.ndarray:
        """ADC readings (channel unit) of the true values ``x`` (same shape)."""
        x = np.asarray(x, dtype=float)
        flat = np.ascontiguousarray(x).ravel()
        return self._quantise(flat, self._noise(flat.size), 0).reshape(x.shape)

    def convert_record(self, x: np.ndarray, n_zero: int) -> tuple[np.ndarray, np.ndarray]:
        """Readings of the record ``x`` (1-D) and then of ``n_zero`` samples
        of 0 (the idle coil after it): the same readings, noise included, as
        ``convert(x)`` followed by ``convert(np.zeros(n_zero))``."""
        x = np.ascontiguousarray(x, dtype=float)
        noise = self._noise(x.size + n_zero)
        s = self.spec
        zero = np.empty(n_zero)
        self.n_clipped += _k.quantise_constant(0.0, n_zero, self.gain, self.offset, noise,
                                               x.size, s.lo, s.lsb, s.hi - s.lsb, zero)
        return self._quantise(x, noise, 0), zero

    def convert_constant(self, value: float, n: int) -> np.ndarray:
        """``convert(np.full(n, value))``."""
        s = self.spec
        out = np.empty(n)
        self.n_clipped += _k.quantise_constant(float(value), n, self.gain, self.offset,
                                               self._noise(n), 0, s.lo, s.lsb, s.hi - s.lsb, out)
        return out

    def mean_reading(self, value: float, n: int) -> float:
        """``float(np.mean(convert(np.full(n, value))))``."""
        s = self.spec
        mean, n_over = _k.mean_reading(float(value), n, self.gain, self.offset, self._noise(n),
                                       s.lo, s.lsb, s.hi - s.lsb)
        self.n_clipped += n_over
        return float(mean)


@dataclass(frozen=True)
class SampledEvent:
    """What the controller gets of one injection event (one cylinder).

    ``t_s`` [s] from switch-on, at the ADC rate; ``u_coil_V`` and
    ``i_coil_A`` the sampled coil voltage and current; ``u_supply_V`` the
    sampled supply over the event; ``t_inj_s`` and ``edges_s`` the switching
    times the controller itself commanded (it generates the pattern, so it
    knows them exactly); ``t_off_s`` = ``t_inj_s``. ``u_coil_zero_V`` and
    ``i_coil_zero_A``: pre-trigger samples of the idle, de-energised coil
    (true value 0) taken just before switch-on, for auto-zero.
    """

    t_s: np.ndarray
    u_coil_V: np.ndarray
    i_coil_A: np.ndarray
    u_supply_V: np.ndarray
    t_inj_s: float
    edges_s: tuple[float, ...]
    u_coil_zero_V: np.ndarray = field(default_factory=lambda: np.zeros(0))
    i_coil_zero_A: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def t_off_s(self) -> float:
        """Switch-off edge of the main pulse [s]."""
        return self.t_inj_s

    @property
    def dt_s(self) -> float:
        """Sample period [s]."""
        return float(self.t_s[1] - self.t_s[0])


class Acquisition:
    """All converters of one ECU board: per cylinder coil current, coil
    voltage and coil temperature; one supply voltage and one gas pressure.

    Every channel has its own ``numpy.random.Generator`` spawned from one
    ``SeedSequence(seed)``, so runs are reproducible and channels are
    independent.
    """

    def __init__(self, n_cylinders: int, config: AcquisitionConfig | None = None,
                 seed: int = 0) -> None:
        self.config = config or AcquisitionConfig()
        cfg = self.config
        n_ch = 3 * n_cylinders + 2
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_ch)]
        noisy = cfg.noise
        self.n_cylinders = n_cylinders
        self.coil_current = tuple(AdcChannel(cfg.coil_current, rngs[i], noisy)
                                  for i in range(n_cylinders))
        self.coil_voltage = tuple(AdcChannel(cfg.coil_voltage, rngs[n_cylinders + i], noisy)
                                  for i in range(n_cylinders))
        self.coil_temperature = tuple(AdcChannel(cfg.coil_temperature, rngs[2 * n_cylinders + i],
                                                 noisy) for i in range(n_cylinders))
        self.supply_voltage = AdcChannel(cfg.supply_voltage, rngs[3 * n_cylinders], noisy)
        self.gas_pressure = AdcChannel(cfg.gas_pressure, rngs[3 * n_cylinders + 1], noisy)

    def sample_event(self, cylinder_index: int, trace: Trace) -> SampledEvent:
        """Sample one plant event of cylinder ``cylinder_index`` (0-based).

        The plant trace must be at the ADC rate (the plant's default 100 kHz).
        """
        dt = float(trace.t_s[1] - trace.t_s[0])
        if abs(dt * self.config.sample_rate_hz - 1.0) > 1e-6:
            raise ValueError(f"trace sampled at {1 / dt:.0f} Hz, the ADC runs at "
                             f"{self.config.sample_rate_hz:.0f} Hz")
        # Per channel the record's samples and then the idle coil's: the
        # order in which each channel's generator draws its noise.
        n0 = self.config.n_pretrigger
        i, i0 = self.coil_current[cylinder_index].convert_record(trace.i_coil_A, n0)
        u, u0 = self.coil_voltage[cylinder_index].convert_record(trace.u_coil_V, n0)
        us = self.supply_voltage.convert_constant(trace.operating_point.u_supply_V,
                                                  trace.t_s.size)
        edges, _ = trace.pattern.edges()
        return SampledEvent(t_s=trace.t_s.copy(), u_coil_V=u, i_coil_A=i, u_supply_V=us,
                            t_inj_s=trace.pattern.t_inj_s, edges_s=tuple(edges.tolist()),
                            u_coil_zero_V=u0, i_coil_zero_A=i0)

    def read_gas_pressure_bar(self, p_true_bar: float, n_avg: int = 16) -> float:
        """Gas pressure [bar] averaged over ``n_avg`` samples (one reading per cycle)."""
        return self.gas_pressure.mean_reading(p_true_bar, n_avg)

    def read_supply_V(self, u_true_V: float, n_avg: int = 16) -> float:
        """Supply voltage [V] averaged over ``n_avg`` samples."""
        return self.supply_voltage.mean_reading(u_true_V, n_avg)

    def read_coil_temperature_C(self, cylinder_index: int, t_true_C: float) -> float:
        """Coil temperature sensor [deg C] of one cylinder (informational)."""
        return float(self.coil_temperature[cylinder_index].convert(t_true_C))
