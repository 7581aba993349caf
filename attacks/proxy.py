"""``mavguard proxy``: a standalone man-in-the-middle between two MAVLink endpoints.

Two endpoints (``--listen``, ``--forward``; see :mod:`attacks.endpoints`)
around the attack stages. Each direction has its own chain built from the
same specs (its own state: a delay stage releases a frame in the direction
it came from; a spoofer injects where the target's frames flow):

    listen --(up chain)--> forward        forward --(down chain)--> listen

Scenario time is the time since the proxy started (integer ns), so
``start_s`` / ``stop_s`` of the specs are seconds after start. One thread, one
selector on both endpoints; the wait ends at the next stage deadline (window
edge, delayed release, spoof period). SIGINT/SIGTERM or ``--duration`` stop it
cleanly; the counters are printed at exit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import selectors
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from agents.config import SigningConfig
from agents.errors import ConfigError
from attacks.base import AttackStage
from attacks.endpoints import Endpoint, open_endpoint, open_zenoh_session
from attacks.registry import build_stage
from attacks.spec import AttackSpec, parse_attack_cli
from bridge.stages import Chain

MAX_WAIT_S = 0.05


@dataclass(frozen=True)
class ProxyConfig:
    """What ``mavguard proxy`` was asked to do."""

    listen: str
    forward: str
    attacks: tuple[AttackSpec, ...]
    duration_s: float | None = None
    signing: SigningConfig | None = None
    rate_hz: float = 50.0
    seed: int = 0
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    quiet: bool = False


class StageChain(Chain):
    """``bridge.stages.Chain`` of attack stages that also tells its next deadline."""

    stages: tuple[AttackStage, ...]

    def next_deadline_ns(self, t_ns: int) -> int | None:
        """Earliest time after ``t_ns`` at which a stage has work in ``poll``."""
        dues = [d for s in self.stages if (d := s.next_deadline_ns(t_ns)) is not None]
        return min(dues) if dues else None


def build_chain(specs: Sequence[AttackSpec], *, signing: SigningConfig | None,
                rate_hz: float, seed: int) -> StageChain:
    """One chain; stage i gets seed ``seed + i`` unless its spec names one."""
    return StageChain([build_stage(s, signing=signing, rate_hz=rate_hz, seed=seed + i)
                       for i, s in enumerate(specs)])


class Proxy:
    """The running proxy: two endpoints, two chains, counters.

    Parameters
    ----------
    config : ProxyConfig
    clock_ns : callable
        Monotonic clock in ns (default ``time.monotonic_ns``); only this
        adapter reads it, the stages get scenario time.
    out : TextIO
        Where attack on/off lines and the final counters go.
    """

    def __init__(self, config: ProxyConfig, *, clock_ns: Callable[[], int] = time.monotonic_ns,
                 out: TextIO | None = None) -> None:
        self.config = config
        self.clock_ns = clock_ns
        self.out = out if out is not None else sys.stdout
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.up = build_chain(config.attacks, signing=config.signing, rate_hz=config.rate_hz,
                              seed=config.seed)
        self.down = build_chain(config.attacks, signing=config.signing,
                                rate_hz=config.rate_hz, seed=config.seed + 1000)
        self.counters = {"up_in": 0, "up_out": 0, "down_in": 0, "down_out": 0}
        self.events: list[dict[str, Any]] = []
        self._zenoh: Any = None
        uses_zenoh = config.listen.startswith("zenoh:") or config.forward.startswith("zenoh:")
        if uses_zenoh:
            self._zenoh = open_zenoh_session(connect=config.zenoh_connect,
                                             listen=config.zenoh_listen)
        self.listen: Endpoint | None = None
        self.forward: Endpoint | None = None
        try:
            self.listen = open_endpoint(config.listen, listen_side=True,
                                        zenoh_session=self._zenoh)
            self.forward = open_endpoint(config.forward, listen_side=False,
                                         zenoh_session=self._zenoh)
        except BaseException:
            self.close()
            raise

    @property
    def listen_uri(self) -> str:
        """The listen URI with the bound port (``udp:HOST:0`` resolved)."""
        address = getattr(self.listen, "address", None)
        if address is None:
            return self.config.listen
        return f"udp:{address[0]}:{address[1]}"

    def stop(self) -> None:
        """Ask the loop to end (thread-safe, signal-safe)."""
        self.stop_event.set()

    def _say(self, text: str) -> None:
        if not self.config.quiet:
            print(text, file=self.out, flush=True)

    def _announce(self, direction: str, chain: StageChain) -> None:
        for event in chain.drain_events():
            event["direction"] = direction
            self.events.append(event)
            self._say(f"proxy: attack {event['stage']} {event['event']} at "
                      f"{event['t_s']:.3f} s ({direction}) {json.dumps(event['params'])}")

    def run(self) -> dict[str, Any]:
        """Forward until stopped or ``duration_s``; returns the counters."""
        assert self.listen is not None and self.forward is not None
        listen, forward = self.listen, self.forward
        counters = self.counters
        # per direction: (name, chain, the endpoint frames come in on, the one they go out on)
        routes = {"up": ("up", self.up, listen, forward),
                  "down": ("down", self.down, forward, listen)}
        sel = selectors.DefaultSelector()
        sel.register(listen.fileno(), selectors.EVENT_READ, "up")
        sel.register(forward.fileno(), selectors.EVENT_READ, "down")
        t0 = self.clock_ns()
        end_ns = None if self.config.duration_s is None else round(self.config.duration_s * 1e9)
        self.ready.set()
        try:
            while not self.stop_event.is_set():
                t_ns = self.clock_ns() - t0
                if end_ns is not None and t_ns >= end_ns:
                    break
                for name, chain, _, dst in routes.values():
                    for f in chain.poll(t_ns):  # frames a stage held back (delay, replay)
                        dst.send(f)
                        counters[f"{name}_out"] += 1
                    self._announce(name, chain)
                for key, _ in sel.select(self._wait_s(t_ns, end_ns)):
                    t_ns = self.clock_ns() - t0
                    name, chain, src, dst = routes[key.data]
                    datagrams = src.recv_nowait()
                    counters[f"{name}_in"] += len(datagrams)
                    for d in datagrams:
                        for f in chain.process(d, t_ns):
                            dst.send(f)
                            counters[f"{name}_out"] += 1
            self._announce("up", self.up)
            self._announce("down", self.down)
        finally:
            sel.close()
        return self.summary()

    def _wait_s(self, t_ns: int, end_ns: int | None) -> float:
        dues = [d for d in (self.up.next_deadline_ns(t_ns), self.down.next_deadline_ns(t_ns),
                            end_ns) if d is not None]
        if not dues:
            return MAX_WAIT_S
        return min(MAX_WAIT_S, max(0.0, (min(dues) - t_ns) / 1e9))

    def summary(self) -> dict[str, Any]:
        """Frame counters of both directions, both endpoints and every stage."""
        out: dict[str, Any] = dict(self.counters)
        if self.listen is not None:
            out["listen"] = dict(self.listen.counters)
        if self.forward is not None:
            out["forward"] = dict(self.forward.counters)
        out["stages"] = {
            f"{d}:{s.name}": dict(s.counters)
            for d, chain in (("up", self.up), ("down", self.down)) for s in chain.stages
        }
        return out

    def close(self) -> None:
        for ep in (self.listen, self.forward):
            if ep is not None:
                ep.close()
        self.listen = self.forward = None
        if self._zenoh is not None:
            self._zenoh.close()
            self._zenoh = None

    def __enter__(self) -> Proxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def signing_from_hex(text: str | None, *, link_id: int = 0) -> SigningConfig | None:
    """``--signing-key``: 64 hex digits, or any other text as a passphrase (SHA-256)."""
    if text is None:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        if not text:
            raise ConfigError("--signing-key: empty key")
        key = hashlib.sha256(text.encode()).digest()
    return SigningConfig(enabled=True, key=key, link_id=link_id)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The proxy's options (shared by ``mavguard proxy`` and ``python -m attacks.proxy``)."""
    parser.add_argument("--listen", required=True, metavar="URI",
                        help="udp:HOST:PORT (bind; replies go to the last client) or zenoh:KEY")
    parser.add_argument("--forward", required=True, metavar="URI",
                        help="udp:HOST:PORT (send there; replies flow back) or zenoh:KEY")
    parser.add_argument("--attack", action="append", default=[], metavar="SPEC",
                        help="KIND:key=value,... e.g. bias:axis=x,magnitude=0.5 (repeatable)")
    parser.add_argument("--target", type=int, default=None, metavar="SYSID",
                        help="the attacked UAV: only the frames this sender sends are "
                             "attacked (for node:via=inbound it is the compromised receiver: "
                             "the frames of every other sender are); default: every sender")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument("--signing-key", default=None, metavar="HEX",
                        help="the key a keyed attacker holds (64 hex digits or a passphrase)")
    parser.add_argument("--link-id", type=int, default=0, help="signing link id (default 0)")
    parser.add_argument("--rate-hz", type=float, default=50.0,
                        help="control rate: spoofed frames per second (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="seed of random attacks")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448")
    parser.add_argument("--quiet", action="store_true", help="print only the final counters")
    return parser


def config_from_args(args: argparse.Namespace) -> ProxyConfig:
    """Validate the options (ConfigError, one line, on any mistake)."""
    if not args.attack:
        raise ConfigError("--attack: at least one attack spec is needed")
    if args.target is not None and not 1 <= args.target <= 255:
        raise ConfigError(f"--target: sysid must be in 1..255, got {args.target}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: must be > 0, got {args.duration}")
    if not args.rate_hz > 0:
        raise ConfigError(f"--rate-hz: must be > 0, got {args.rate_hz}")
    for name in ("listen", "forward"):
        uri = getattr(args, name)
        if not uri.startswith(("udp:", "zenoh:")):
            raise ConfigError(f"--{name}: bad URI {uri!r} (want udp:HOST:PORT or zenoh:KEY)")
    specs = tuple(parse_attack_cli(text, target=args.target, duration_s=args.duration,
                                   label="--attack") for text in args.attack)
    return ProxyConfig(
        listen=args.listen, forward=args.forward, attacks=specs, duration_s=args.duration,
        signing=signing_from_hex(args.signing_key, link_id=args.link_id),
        rate_hz=args.rate_hz, seed=args.seed, zenoh_connect=tuple(args.zenoh_connect),
        zenoh_listen=tuple(args.zenoh_listen), quiet=args.quiet,
    )


def run_proxy(config: ProxyConfig, *, out: TextIO | None = None,
              on_ready: Callable[[Proxy], None] | None = None) -> int:
    """Open, run until stopped, print counters, close; returns the exit status.

    SIGINT/SIGTERM stop the loop when called from the main thread.
    """
    out = out if out is not None else sys.stdout
    with Proxy(config, out=out) as proxy:
        previous: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: proxy.stop())
        try:
            if not config.quiet:
                print(f"proxy: {proxy.listen_uri} <-> {config.forward}, "
                      f"{len(config.attacks)} attack(s)", file=out, flush=True)
                if config.signing is None and any(s.keyed for s in config.attacks):
                    print("proxy: note: keyed attack without --signing-key: altered signed "
                          "frames keep their old (now invalid) signature", file=out, flush=True)
            if on_ready is not None:
                on_ready(proxy)
            summary = proxy.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        print(f"proxy: counters {json.dumps(summary, sort_keys=True)}", file=out, flush=True)
    return 0


def main(argv: Sequence[str] | None = None, *,
         on_ready: Callable[[Proxy], None] | None = None) -> int:
    """``python -m attacks.proxy ...`` (same options as ``mavguard proxy``)."""
    parser = add_arguments(argparse.ArgumentParser(prog="mavguard proxy"))
    args = parser.parse_args(argv)
    try:
        return run_proxy(config_from_args(args), on_ready=on_ready)
    except ConfigError as exc:
        print(f"mavguard proxy: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
