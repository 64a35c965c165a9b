"""The one registry of test protocols: how a run of a given env is evaluated and reported.

A :class:`Protocol` bundles what the experiment layer does with a task's runs: evaluate a run
directory (``results.json``, figures), its default number of test rollouts, and the table (and pooled
figure) of many runs' results. Protocols are keyed by env id:

* ``SPMTCartPole-v0``: the paper's cart-pole protocol (:mod:`~spmt_rl.experiments.cartpole`);
* ``SPMTLynxArm-v0``: the block-stacking protocol (:mod:`~spmt_rl.experiments.arm`);
* every other env: the goal-conditioned protocol (:mod:`~spmt_rl.experiments.generic`), never
  another task's.

A task of your own may register a protocol of its own with :func:`register_protocol` (from the module
that registers its env, say); without one it gets the goal-conditioned protocol. ``results.json``
records the protocol's name, so that ``spmt-rl report`` tables every run by the protocol that scored it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["GENERIC", "PROTOCOLS", "Protocol", "bare_env_id", "protocol_for", "protocol_named", "protocol_of",
           "register_protocol"]

#: the name of the goal-conditioned protocol, for envs without one of their own
GENERIC = "goal-conditioned"


@dataclass(frozen=True)
class Protocol:
    """How the runs of one task are tested and reported.

    Attributes:
        name: recorded as ``protocol`` in every ``results.json`` it writes.
        evaluate: ``evaluate(run_dir, agents, env, preset, rollouts, seed, **options) -> results``: test a run
            (``agents``: its agent, or its independent controllers; ``preset``: its ``preset.json``), write
            ``results.json`` and figures, return what it wrote.
        rollouts: the default number of test rollouts (per target, or per block).
        report: ``report(rows, figure=None, **options) -> str``: the table of many runs' ``results.json``
            contents (``rows``), and with ``figure`` (a path) a pooled figure saved there.
        evaluate_options, report_options: the keyword options ``evaluate`` and ``report`` take beyond those
            (for example the cart-pole's ``generalisation``); any other is refused with a clear error.
    """

    name: str
    evaluate: Callable[..., dict[str, Any]]
    rollouts: int
    report: Callable[..., str]
    evaluate_options: tuple[str, ...] = field(default=())
    report_options: tuple[str, ...] = field(default=())

    def check_options(self, kind: str, options: dict[str, Any]) -> None:
        """``ValueError`` for an option (given, not None) that this protocol's ``evaluate`` or ``report``
        does not take."""
        known = self.evaluate_options if kind == "evaluate" else self.report_options
        unknown = sorted(k for k, v in options.items() if v is not None and k not in known)
        if unknown:
            raise ValueError(f"the {self.name} protocol's {kind} takes no {', '.join(unknown)} "
                             f"(it takes {', '.join(known) or 'no options'})")


#: env id -> protocol; the shipped tasks' are added on first use (:func:`protocol_for`)
PROTOCOLS: dict[str, Protocol] = {}
_BY_NAME: dict[str, Protocol] = {}
#: the modules that register the shipped protocols when imported
_BUILTIN = ("cartpole", "arm", "generic")


def register_protocol(env_id: str | None, protocol: Protocol) -> None:
    """Register ``protocol`` for ``env_id`` (None: by name only, as the goal-conditioned one is).

    Raises:
        ValueError: another protocol holds the env id or the name already.
    """
    for table, key in ((PROTOCOLS, env_id), (_BY_NAME, protocol.name)):
        if key is None:
            continue
        old = table.get(key)
        if old is not None and old is not protocol:
            raise ValueError(f"{key!r} has a protocol already ({old.name})")
        table[key] = protocol


def _builtins() -> None:
    for module in _BUILTIN:
        importlib.import_module(f"{__package__}.{module}")


def bare_env_id(env_id: str) -> str:
    """The env id without a ``module:`` prefix (Gymnasium's ``gym.make("module:Env-v0")``)."""
    return env_id.rsplit(":", 1)[-1]


def protocol_for(env_id: str) -> Protocol:
    """The protocol of ``env_id``: its own where one is registered, else the goal-conditioned one."""
    _builtins()
    return PROTOCOLS.get(bare_env_id(env_id), _BY_NAME[GENERIC])


def protocol_named(name: str) -> Protocol:
    """The protocol called ``name``; ``ValueError`` naming the known ones."""
    _builtins()
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown protocol {name!r}; known: {sorted(_BY_NAME)}") from None


def protocol_of(row: dict[str, Any]) -> Protocol:
    """The protocol that scored a ``results.json`` (``row``): the one it names, or, for results written
    before results named their protocol, the protocol of its preset's env."""
    if "protocol" in row:
        return protocol_named(row["protocol"])
    from .presets import PRESETS

    preset = PRESETS.get(row.get("preset"))
    if preset is None:
        raise ValueError(f"{row.get('name', 'a run')}: its results.json names no protocol and no known preset "
                         f"({row.get('preset')!r}); evaluate it again")
    return protocol_for(preset.env_id)


def report_rows(rows: Sequence[dict[str, Any]], figure: Path | None = None, **options) -> str:
    """The table of ``rows`` (``results.json`` contents) by their protocol (:func:`protocol_of`), with its
    figure and options.

    Raises:
        ValueError: the rows come from runs of more than one protocol, or an option the protocol does not take.
    """
    protocols = {p.name: p for p in map(protocol_of, rows)}
    if len(protocols) > 1:
        raise ValueError(f"report the runs of one protocol at a time: these directories hold {sorted(protocols)} runs")
    (protocol,) = protocols.values()
    protocol.check_options("report", options)
    return protocol.report(list(rows), figure=figure, **{k: v for k, v in options.items() if v is not None})
