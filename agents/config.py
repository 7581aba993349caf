"""Configuration records shared by the math core and the runtime.

These are plain frozen dataclasses: the scenario loader (``tools.scenario``)
builds them from TOML, the agents core consumes them. Nothing here reads a
file, a clock or the environment.

Conventions (SPEC §2): agent ids are 1-based and equal the MAVLink system id;
state per agent is ordered per axis ``[p_x, v_x, p_y, v_y(, p_z, v_z)]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from agents.errors import ConfigError

# Defaults of the implementation (SPEC §2: stabilising gains are negative
# with the sign convention of the consensus law u_i = K/|N_i| sum[(x_i-h_i)-(x_j-h_j)]).
DEFAULT_K_POS = -2.0
DEFAULT_K_VEL = -2.5
DEFAULT_ORIGIN = (-35.363261, 149.165230, 584.0)
"""Geodetic point (lat_deg, lon_deg, alt_m AMSL) of the local frame's origin by default:
ArduPilot SITL's home (CMAC, Canberra), where ground stations and SITL users expect a
simulated vehicle; which ``bridge.scene`` (Foxglove) uses too."""


@dataclass(frozen=True)
class EnvironmentConfig:
    """The world the emulators fly in (scenario table ``[environment]``).

    Emulator only: the monitors keep their model (no wind, no gusts), so these are
    disturbances the monitors do not know about (see :mod:`agents.emulator`).
    """

    wind_accel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Steady wind force per unit mass on every vehicle, ``[x, y, z]`` m/s^2 (a 2-D swarm
    ignores z)."""
    gust_std: float = 0.0
    """Stationary std of the per-vehicle gusts, m/s^2 per axis (first-order Gauss-Markov,
    seeded per vehicle)."""
    gust_tau_s: float = 1.0
    """Correlation time of the gusts, s (> 0)."""

    def __post_init__(self) -> None:
        if len(self.wind_accel) != 3:
            raise ConfigError(f"wind_accel must be [x, y, z], got {self.wind_accel!r}")
        if self.gust_std < 0 or self.gust_tau_s <= 0:
            raise ConfigError(f"gust_std must be >= 0 and gust_tau_s > 0, got "
                              f"{self.gust_std!r}, {self.gust_tau_s!r}")


@dataclass(frozen=True)
class VehicleConfig:
    """Per-axis vehicle model and controller gains (identical for every agent).

    ``alpha``, ``beta``, the gains and the noise levels are the model the monitors design
    for. ``max_accel``, ``true_alpha``, ``true_beta`` and ``environment`` act on the
    emulator only (model error and unknown disturbances); the emulator receives this
    record, which is why the environment travels in it.
    """

    alpha: float = 0.0
    beta: float = 0.0
    k_pos: float = DEFAULT_K_POS
    k_vel: float = DEFAULT_K_VEL
    process_noise: float = 0.0
    """Standard deviation of the acceleration noise, m/s^2 (seeded)."""
    sensor_noise_m: float = 0.0
    """Standard deviation of the noise on the sensed (and broadcast) position, m (seeded)."""
    max_accel: float | None = None
    """Saturation of the commanded acceleration, m/s^2 (the norm of ``u`` over the axes is
    limited to it, direction kept); None: no limit. Emulator only."""
    true_alpha: float | None = None
    """The emulator's own ``alpha`` (model error); None: ``alpha``."""
    true_beta: float | None = None
    """The emulator's own ``beta`` (model error); None: ``beta``."""
    environment: EnvironmentConfig = EnvironmentConfig()
    """Wind and gusts (emulator only)."""

    @property
    def emulated(self) -> VehicleConfig:
        """The dynamics the emulator flies: ``alpha``/``beta`` replaced by
        ``true_alpha``/``true_beta`` where given."""
        return replace(
            self,
            alpha=self.alpha if self.true_alpha is None else self.true_alpha,
            beta=self.beta if self.true_beta is None else self.true_beta,
        )


@dataclass(frozen=True)
class SwarmConfig:
    """Swarm size, communication graph, formation and initial conditions."""

    agents: int = 6
    edges: tuple[tuple[int, int], ...] = ()
    """Undirected edges between 1-based agent ids, each pair once with a < b."""
    graph_name: str = "cycle"
    offsets: tuple[tuple[float, ...], ...] = ()
    """Formation offsets h~_i, one tuple of ``axes`` floats per agent (agent i at index i-1)."""
    formation_name: str = "hexagon"
    radius_m: float = 2.0
    initial: str = "random"
    """"random" (seeded, within ``initial_spread_m`` of the origin) or "formation"."""
    initial_spread_m: float = 3.0
    axes: int = 2
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    """WGS-84 point (lat_deg, lon_deg, alt_m AMSL) of the local NED origin; the ground
    station telemetry (``bridge.telemetry``) places the swarm there."""

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(range(1, self.agents + 1))

    @property
    def state_dim(self) -> int:
        """n = 2 * axes: states per agent."""
        return 2 * self.axes


@dataclass(frozen=True)
class MonitorConfig:
    """Monitor (bank of UIOs), threshold logic and removal settings."""

    enabled: bool = True
    remove: bool = True
    quorum: int = 1
    false_alarm_probability: float = 1e-9
    """Per-test false-alarm probability of the chi-square residual test."""
    persistence_ticks: int = 2
    """Consecutive ticks an outcome must hold before it becomes a decision or alarm."""
    missing_timeout_s: float = 0.2
    """A neighbour whose state has been missing (held, not fresh) this long is isolated as a
    communication attack (DoS, jamming, frames rejected by the signature check)."""
    sequential: bool = True
    """Run the sequential test (:mod:`agents.sequential`) beside the one-shot chi-square: a
    filter is above threshold when either test is."""
    false_alarms_per_hour: float = 0.01
    """Bound on the expected false crossings of the sequential tests per hour of flight, over
    all the swarm's F filters of d dof together (their threshold
    ``h = ln(F (1 + d) rate_hz 3600 / this)``, :mod:`agents.sequential`)."""
    sequential_shift: float = 1.0
    """Mean shift of the whitened innovation (Mahalanobis norm, in innovation std) the
    sequential test's normal mixture is centred on."""
    sequential_window_s: float = 1.0
    """Longest run of innovations the sequential test sums, s."""
    common_mode: bool | None = None
    """Estimate a common-mode acceleration (the same on every vehicle: a steady wind) as a
    random-walk state of every filter, so that the residuals do not carry it
    (:mod:`agents.filters`). None: on when the scenario declares an ``[environment]`` (wind
    or gusts), else off."""
    sequential_variance_ratio: float = 3.0
    """Variance ratio of a whitened innovation component the sequential variance test
    (zero-mean attacks: noise) is centred on."""


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing on every link."""

    enabled: bool = False
    key: bytes = field(default=b"", repr=False)
    """32-byte secret key (SHA-256 of the passphrase, or the hex key, or derived from the seed)."""
    link_id: int = 0
