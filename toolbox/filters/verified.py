"""Deployment of a verified filter (paper Algorithm 2): act only from states inside the certified region.

    if z_0 ∈ Ω (the region the certificate holds on):  u_t = φ(z_t, π_task(z_t)) for t = 0, 1, …
    else:                                              Reject() or Fallback()

``Reject()`` refuses to act (e.g. hand control back to a human driver): the call raises
:class:`Rejected`. ``Fallback()`` hands the interaction to a more conservative filter that is
certified at z_0, e.g. the physical-space baseline (the layered architecture of the paper's Sec. 6).
In receding mode the membership test is repeated at every z_t, for control horizons longer than the
verified T.

Online use::

    verification = toolbox.conformal.verify(scenario, qp_filter, method="jist", n_samples=N, confidence=β, seed=0)
    guard = VerifiedFilter.from_verification(verification, fallback_filter=physical_filter)
    u = guard(z_t, u_task).actions          # z_t (n,) online, or a batch (B, n)

(``VerifiedFilter(certificate, region, filter, ...)`` builds the same from the parts.)
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass

import torch

from toolbox.filters.protocol import FilterOutput, SafetyFilter

__all__ = ["VerifiedFilter", "Verified", "VerifiedOutput", "Decision", "Rejected", "ACTIONS", "REJECTED_STATUS"]

ACTIONS = ("filter", "fallback", "reject")
"""What a decision can do with a row; ``VerifiedOutput.mode`` holds the index into this tuple."""
_FILTER, _FALLBACK, _REJECT = 0, 1, 2

REJECTED_STATUS = -1
"""``VerifiedOutput.status`` of a rejected row: no filter ran there, so no :class:`FilterStatus` applies."""

_LOGGER = logging.getLogger(__name__)


@dataclass(frozen=True)
class Decision:
    """One membership check of Algorithm 2 for one row.

    Attributes:
        step: index of the filter call the check was made at (0: the first call, at z_0).
        row: row of the batch (0 for a single state).
        in_region: whether z_step lay in the certified region.
        action: "filter" (the verified filter acts), "fallback" (the fallback filter acts) or "reject".
    """

    step: int
    row: int
    in_region: bool
    action: str


@dataclass(frozen=True)
class VerifiedOutput(FilterOutput):
    """A :class:`FilterOutput` plus what Algorithm 2 did per row.

    Rejected rows have NaN actions and value, ``intervened`` True and status :data:`REJECTED_STATUS`.

    Attributes:
        mode: (B,) int8 index into :data:`ACTIONS`: 0 filter, 1 fallback, 2 reject.
    """

    mode: torch.Tensor

    @property
    def rejected(self) -> torch.Tensor:
        """(B,) bool: rows on which no action is certified."""
        return self.mode == _REJECT

    @property
    def fell_back(self) -> torch.Tensor:
        """(B,) bool: rows on which the fallback filter acted."""
        return self.mode == _FALLBACK


class Rejected(RuntimeError):
    """Algorithm 2's Reject(): the state is outside the certified region and no fallback is configured.

    Attributes:
        output: the :class:`VerifiedOutput` of the call (actions of the rejected rows are NaN; the
            other rows are filtered as usual), or None when raised by :meth:`VerifiedFilter.start`.
        rejected: (B,) bool, the rejected rows.
        decisions: the decisions of the check that rejected them (empty if the rows were rejected
            at an earlier start in non-receding mode and not checked again).
    """

    def __init__(self, message: str, *, rejected: torch.Tensor, output: VerifiedOutput | None = None,
                 decisions: tuple[Decision, ...] = ()) -> None:
        super().__init__(message)
        self.rejected = rejected
        self.output = output
        self.decisions = decisions


NUMERICS = ("warn", "certified", "error", "ignore")
"""What :class:`VerifiedFilter` does when deployment would run other numerics than the certificate's."""


def _deployed_numerics(certificate, filter, numerics: str):
    """``filter``, or a copy with ``online=False`` (``numerics="certified"``), after comparing a one-state
    call's numerics with the certificate's."""
    import copy

    from toolbox.filters.numerics import batched_numerics
    from toolbox.filters.online import single_state_numerics

    certified = (getattr(certificate, "backend", ""), getattr(certificate, "dtype", ""))
    if not certified[0] or numerics == "ignore":
        return filter
    deployed = single_state_numerics(filter)
    if deployed == certified:
        return filter
    if numerics == "certified":
        if getattr(filter, "online", None) is None:
            raise ValueError(f"numerics='certified': the filter runs {deployed} on one state, the certificate "
                             f"{certified}, and it has no `online` switch")
        twin = copy.copy(filter)
        twin.online = False
        if single_state_numerics(twin) != certified:
            raise ValueError(f"numerics='certified': even without its online path the filter runs "
                             f"{batched_numerics(getattr(filter, 'scenario', None))}, the certificate {certified}")
        return twin
    message = (f"the certificate was computed on {certified[0]} ({certified[1]}), but one-state calls of this filter "
               f"run {deployed[0]} ({deployed[1]}); the two decide the same except within about 1e-4 of δ. "
               f"Pass numerics='certified' to deploy the certified numerics, or numerics='ignore'")
    if numerics == "error":
        raise ValueError(message)
    warnings.warn(message, UserWarning, stacklevel=3)
    return filter


class VerifiedFilter(SafetyFilter):
    """Algorithm 2: deploy ``filter`` only from states inside the region its certificate holds on.

    The first call (or :meth:`start`) checks z_0 ∈ region per row and fixes each row's mode for the
    episode: inside → ``filter``; outside → ``fallback_filter`` (``on_reject="fallback"``) or no
    action (``on_reject="reject"``). With ``receding=True`` the check is repeated at every call, on z_t.
    Rejection raises :class:`Rejected` (the exception carries the output of the other rows), unless
    ``raise_on_reject=False``, in which case the rejected rows get NaN actions and are flagged in
    :attr:`VerifiedOutput.mode` (for batch studies of rejection rates).

    Every check appends one frozen :class:`Decision` per row to :attr:`decisions` (``record=False``
    turns this off for large batches) and emits one record to ``logger``: DEBUG when every row is
    inside, WARNING when a row falls back or is rejected.

    Single states: a 1-D state (n,) with a 1-D task action (m_e,) gives a :class:`VerifiedOutput`
    whose actions are (m_e,) and whose other fields are 0-d.

    Args:
        certificate: the certificate of ``filter`` on ``region`` (a
            :class:`toolbox.conformal.Certificate`, or the ``Verification`` holding it); its ``level``,
            ``method`` and recorded hashes of V and h_L, where present, must match the region's. Prefer
            :meth:`from_verification`, which takes certificate, region and filter from `verify`'s result.
        region: anything with ``contains(states (B, n)) -> (B,) bool``, e.g.
            ``toolbox.conformal.regions.SafeSetRegion`` or ``TrustedInferenceRegion``.
        filter: the verified safety filter φ.
        fallback_filter: the backup filter of Fallback(), e.g. the physical-space baseline.
        on_reject: "reject" or "fallback"; None means "fallback" if a fallback filter is given, else "reject".
        receding: check z_t ∈ region at every call instead of only at z_0.
        raise_on_reject: raise :class:`Rejected` when a row is rejected (else flag it and return).
        record: keep the :class:`Decision` log.
        logger: where the checks are logged; ``logging.getLogger("toolbox.filters.verified")`` by default.
        numerics: what to do when a one-state call of ``filter`` would run other numerics than the
            certificate's (``backend``/``dtype``: every `verify` rolls out batches on the float32 torch
            twins, while a filter with ``online=True`` serves one state on the float64 CasADi fast path):
            ``"warn"`` (default) warns once here, ``"certified"`` deploys a copy of ``filter`` with
            ``online=False`` so that every call runs the certified numerics, ``"error"`` raises, ``"ignore"``
            accepts. The two paths decide the same except within 1e-4 of δ (tested on 10^4 P_0 states,
            ``tests/test_numerics.py``). Certificates that do not record their numerics are not checked.

    Raises:
        ValueError: on an unknown ``on_reject``, "fallback" without a fallback filter, a region
            without ``contains``, or a certificate whose level or method contradicts the region's.
    """

    def __init__(self, certificate, region, filter: SafetyFilter, *, fallback_filter: SafetyFilter | None = None,
                 on_reject: str | None = None, receding: bool = False, raise_on_reject: bool = True,
                 record: bool = True, logger: logging.Logger | None = None, numerics: str = "warn") -> None:
        if numerics not in NUMERICS:
            raise ValueError(f"numerics must be one of {NUMERICS}, got {numerics!r}")
        if on_reject is None:
            on_reject = "fallback" if fallback_filter is not None else "reject"
        if on_reject not in ("reject", "fallback"):
            raise ValueError(f"on_reject must be 'reject' or 'fallback', got {on_reject!r}")
        if on_reject == "fallback" and fallback_filter is None:
            raise ValueError("on_reject='fallback' needs a fallback_filter")
        if not callable(getattr(region, "contains", None)):
            raise ValueError(f"region must have a contains(states) method, got {type(region).__name__}")
        if not callable(getattr(filter, "filter", None)):
            raise ValueError(f"filter must be a SafetyFilter, got {type(filter).__name__}")
        if fallback_filter is not None and not callable(getattr(fallback_filter, "filter", None)):
            raise ValueError(f"fallback_filter must be a SafetyFilter, got {type(fallback_filter).__name__}")
        inner = getattr(certificate, "certificate", None)
        if inner is not None and hasattr(inner, "violation"):  # a Verification passed as the certificate
            certificate = inner
        _check_certificate(certificate, region, filter)
        filter = _deployed_numerics(certificate, filter, numerics)
        self.verification = None  # set by from_verification
        self.certificate = certificate
        self.region = region
        self.safety_filter = filter
        self.fallback_filter = fallback_filter
        self.on_reject = on_reject
        self.receding = bool(receding)
        self.raise_on_reject = bool(raise_on_reject)
        self.record = bool(record)
        self.logger = logger if logger is not None else _LOGGER
        self._decisions: list[Decision] = []
        self._modes: torch.Tensor | None = None  # per-row mode fixed at start (non-receding)
        self._step = 0

    @classmethod
    def from_verification(cls, verification, *, fallback_filter: SafetyFilter | None = None,
                          on_reject: str | None = None, receding: bool = False, raise_on_reject: bool = True,
                          record: bool = True, logger: logging.Logger | None = None,
                          numerics: str = "warn") -> "VerifiedFilter":
        """Algorithm 2 from the result of `toolbox.conformal.verify`: its certificate, region and filter.

        The region (Ω_δ or Ω_δ|h, with the very V, δ and h_L that were verified) and the filter are taken
        from ``verification``, so nothing is rebuilt or matched by hand.

        Args:
            verification: a `toolbox.conformal.Verification` (``certificate``, ``region``, ``safety_filter``).
            fallback_filter: the backup filter of Fallback(), e.g. the physical-space baseline (ideally
                verified too).
            on_reject: as for the constructor.
            receding: as for the constructor.
            raise_on_reject: as for the constructor.
            record: as for the constructor.
            logger: as for the constructor.
            numerics: as for the constructor.

        Raises:
            ValueError: if ``verification`` is not a verification result (no certificate, region or filter),
                or on any argument the constructor rejects.
        """
        missing = [name for name in ("certificate", "region", "safety_filter") if not hasattr(verification, name)]
        if missing:
            raise ValueError(f"verification must be the result of toolbox.conformal.verify (a Verification), got "
                             f"{type(verification).__name__} without {missing}")
        guard = cls(verification.certificate, verification.region, verification.safety_filter,
                    fallback_filter=fallback_filter, on_reject=on_reject, receding=receding,
                    raise_on_reject=raise_on_reject, record=record, logger=logger, numerics=numerics)
        guard.verification = verification
        return guard

    # ---- what the verified filter is ------------------------------------------------------------
    @property
    def level(self) -> float:  # type: ignore[override]  # the protocol's attribute, read-only here
        """δ of the verified filter."""
        return self.safety_filter.level

    @property
    def value(self):
        """V of the verified filter (if it has one)."""
        return getattr(self.safety_filter, "value", None)

    @property
    def bound(self):
        """The opponent bound of the verified filter (if it has one)."""
        return getattr(self.safety_filter, "bound", None)

    @property
    def decisions(self) -> tuple[Decision, ...]:
        """Every decision logged so far, oldest first."""
        return tuple(self._decisions)

    @property
    def started(self) -> bool:
        """Whether z_0 has been checked (by :meth:`start` or the first call) since the last :meth:`reset`."""
        return self._modes is not None

    def describe(self) -> str:
        region = getattr(self.region, "describe", lambda: type(self.region).__name__)()
        fallback = ""
        if self.on_reject == "fallback":
            assert self.fallback_filter is not None  # the constructor requires one for on_reject="fallback"
            fallback = f", fallback: {self.fallback_filter.describe()}"
        return (f"verified ({'receding' if self.receding else 'initial-state'} check, on reject: {self.on_reject}) "
                f"{self.safety_filter.describe()}, region: {region}{fallback}")

    def with_level(self, level: float) -> "SafetyFilter":
        raise NotImplementedError("a verified filter is certified at one level; verify the filter at the new "
                                  "level and wrap it in a new VerifiedFilter")

    # ---- Algorithm 2 ----------------------------------------------------------------------------
    def reset(self, *, clear_decisions: bool = False) -> None:
        """Start a new episode: the next call checks its states as z_0 again."""
        self._modes = None
        self._step = 0
        if clear_decisions:
            self._decisions.clear()

    def start(self, initial_states: torch.Tensor) -> tuple[Decision, ...]:
        """Check z_0 ∈ region and fix each row's mode for the episode (any earlier episode is reset).

        Args:
            initial_states: (n,) one z_0 or (B, n) a batch.

        Returns:
            The decisions, one per row (also when ``record`` is off). Never raises :class:`Rejected`:
            rejection happens at the filter calls.

        Raises:
            ValueError: on a state that is not a finite floating-point tensor of shape (n,) or (B, n),
                or a region whose ``contains`` does not return a (B,) bool tensor.
        """
        states, _ = _as_batch("initial_states", initial_states)
        self.reset()
        modes, decisions = self._check(states)
        self._modes = modes
        return decisions

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> VerifiedOutput:
        """u_t = φ(z_t, u_task) where certified; the fallback filter or Reject() elsewhere.

        Args:
            states: (B, n) information states z_t, or one state (n,).
            task_actions: (B, m_e) task actions, or one action (m_e,) with a single state.

        Returns:
            The :class:`VerifiedOutput` (squeezed to one row for a single state).

        Raises:
            Rejected: if a row is rejected and ``raise_on_reject`` is set.
            ValueError: on bad shapes or non-finite inputs, or, in non-receding mode, a batch size
                other than the one the episode started with. A batch of 0 states gives an empty output
                (no region check, no decision logged).
        """
        batch, single = _as_batch("states", states)
        actions, single_action = _as_batch("task_actions", task_actions)
        if single != single_action or actions.shape[0] != batch.shape[0]:
            raise ValueError(f"task_actions must have one row per state: states {tuple(states.shape)}, "
                             f"task_actions {tuple(task_actions.shape)}")
        if batch.shape[0] == 0:  # nothing to check or filter; the episode is left as it is
            return VerifiedOutput(actions=actions.clone(), intervened=torch.zeros(0, dtype=torch.bool),
                                  value=torch.zeros(0, dtype=batch.dtype), status=torch.zeros(0, dtype=torch.int8),
                                  mode=torch.zeros(0, dtype=torch.int8))
        decisions: tuple[Decision, ...] = ()
        if self._modes is None:
            self._step = 0
            self._modes, decisions = self._check(batch)
        else:
            self._step += 1
            if self.receding:
                self._modes, decisions = self._check(batch)
            elif self._modes.shape[0] != batch.shape[0]:
                raise ValueError(f"states must have the {self._modes.shape[0]} rows the episode started with, got "
                                 f"{batch.shape[0]}; call reset() or start() for a new episode")
        output = self._apply(batch, actions, self._modes)
        rejected = output.rejected
        if single:
            output = VerifiedOutput(actions=output.actions[0], intervened=output.intervened[0],
                                    value=output.value[0], status=output.status[0], mode=output.mode[0])
        if self.raise_on_reject and bool(rejected.any()):
            n = int(rejected.sum())
            raise Rejected(f"{n} of {rejected.numel()} states are outside the certified region "
                           f"({getattr(self.region, 'describe', lambda: 'region')()}) at step {self._step}; "
                           f"no verified action", rejected=rejected, output=output, decisions=decisions)
        return output

    # ---- internals ------------------------------------------------------------------------------
    def _check(self, states: torch.Tensor) -> tuple[torch.Tensor, tuple[Decision, ...]]:
        """Region membership → modes (B,) int8 and the decisions; logs them."""
        with torch.no_grad():
            inside = self.region.contains(states)
        if not isinstance(inside, torch.Tensor) or inside.dtype != torch.bool or inside.shape != states.shape[:1]:
            raise ValueError(f"region.contains must return a bool tensor of shape ({states.shape[0]},), got "
                             f"{getattr(inside, 'dtype', type(inside).__name__)} {tuple(getattr(inside, 'shape', ()))}")
        outside_mode = _FALLBACK if self.on_reject == "fallback" else _REJECT
        modes = torch.where(inside, _FILTER, outside_mode).to(torch.int8)
        inside_list = inside.tolist()
        decisions = tuple(Decision(step=self._step, row=row, in_region=bool(flag),
                                   action=ACTIONS[_FILTER] if flag else ACTIONS[outside_mode])
                          for row, flag in enumerate(inside_list))
        if self.record:
            self._decisions.extend(decisions)
        n_out = len(inside_list) - sum(inside_list)
        if n_out:
            self.logger.warning("verified filter, step %d: %d of %d states outside the region -> %s",
                                self._step, n_out, len(inside_list), self.on_reject)
        else:
            self.logger.debug("verified filter, step %d: all %d states inside the region -> filter",
                              self._step, len(inside_list))
        return modes, decisions

    def _apply(self, states: torch.Tensor, task_actions: torch.Tensor, modes: torch.Tensor) -> VerifiedOutput:
        B = states.shape[0]
        actions = torch.full_like(task_actions, math.nan)
        value = torch.full((B,), math.nan, dtype=states.dtype, device=states.device)
        intervened = torch.ones(B, dtype=torch.bool, device=states.device)
        status = torch.full((B,), REJECTED_STATUS, dtype=torch.int8, device=states.device)
        for mode, chosen in ((_FILTER, self.safety_filter), (_FALLBACK, self.fallback_filter)):
            rows = (modes == mode).nonzero(as_tuple=True)[0]
            if rows.numel() == 0:
                continue
            # rows in fallback mode exist only with on_reject="fallback", which requires a fallback filter
            assert chosen is not None
            if rows.numel() == B:  # the common case: no gather / scatter
                out = chosen.filter(states, task_actions)
            else:
                out = chosen.filter(states[rows], task_actions[rows])
            actions[rows] = out.actions.to(actions.dtype)
            value[rows] = out.value.to(value.dtype)
            intervened[rows] = out.intervened
            status[rows] = out.status.to(torch.int8)
        return VerifiedOutput(actions=actions, intervened=intervened, value=value, status=status, mode=modes.clone())


Verified = VerifiedFilter


def _as_batch(name: str, x) -> tuple[torch.Tensor, bool]:
    """(B, d) view of a (d,) or (B, d) finite floating-point tensor, and whether it was a single row."""
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point torch.Tensor, got "
                         f"{getattr(x, 'dtype', type(x).__name__)}")
    if x.ndim not in (1, 2) or x.shape[-1] == 0:
        raise ValueError(f"{name} must have shape (n,) or (batch, n), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return (x[None, :], True) if x.ndim == 1 else (x, False)


def _check_certificate(certificate, region, safety_filter) -> None:
    """The certificate must be about this region (level, method, V and h_L where it records their hashes).

    A different filter description only warns (descriptions are for people; the hashes identify).
    """
    if certificate is None:
        raise ValueError("certificate must be given (the certificate of filter on region)")
    for attribute in ("level", "method"):
        certified, actual = getattr(certificate, attribute, None), getattr(region, attribute, None)
        if certified is None or actual is None:
            continue
        same = (math.isclose(float(certified), float(actual), rel_tol=0, abs_tol=1e-12) if attribute == "level"
                else str(certified).lower() == str(actual).lower())
        if not same:
            raise ValueError(f"the certificate's {attribute} {certified!r} does not match the region's {actual!r}")
    for attribute, network in (("value_hash", getattr(region, "value", None)),
                               ("inference_score_hash", getattr(region, "inference_score", None))):
        certified = getattr(certificate, attribute, "")
        if isinstance(certified, str) and certified and network is not None:
            from toolbox.identity import object_hash

            if object_hash(network) != certified:
                name = "V" if attribute == "value_hash" else "h_L"
                raise ValueError(f"the certificate's {attribute} does not match the region's {name}: the certificate "
                                 f"is about another network")
    certified_filter = getattr(certificate, "filter", None)
    describe = getattr(safety_filter, "describe", None)
    if isinstance(certified_filter, str) and certified_filter and callable(describe):
        if certified_filter != describe():
            warnings.warn(f"the certificate was issued for {certified_filter!r}, not for {describe()!r}",
                          UserWarning, stacklevel=3)
