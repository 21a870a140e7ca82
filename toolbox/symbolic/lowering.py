"""The one CasADi → torch lowering: an SX ``Function`` becomes a batched, differentiable torch callable.

:func:`lower` rebuilds the Function with CasADi's common-subexpression elimination, walks its SX
algorithm once (``instruction_id`` / ``instruction_input`` / ``instruction_output`` /
``instruction_constant``) and generates straight-line Python source (kept as ``TorchFunction.source``;
:mod:`toolbox.symbolic.codegen` writes it)
in which each CasADi work register is a torch tensor holding one scalar entry for the whole batch. The
program is one elementwise torch call per SX operation, with no interpreter loop at call time.

Layout conventions:

* An input of CasADi shape ``(r, c)`` takes a tensor ``(..., r * c)``: the matrix flattened
  column-major, as CasADi stores it, after any leading batch dimensions. A matrix input
  (``r > 1`` and ``c > 1``) also takes ``(..., r, c)``. An unbatched ``(r * c,)`` tensor is fine, and a
  scalar input also takes a 0-d tensor or a Python number. Entries of a sparse input that are
  structural zeros are ignored.
* Leading batch dimensions of different inputs broadcast, e.g. ``(B, 1, n)`` with ``(1, K, m)``.
* An output of CasADi shape ``(r, c)`` is returned as ``(..., r * c)`` column-major (so a scalar
  output is ``(..., 1)``), or as ``(..., r, c)`` with ``matrix_outputs=True``. Sparse outputs are
  densified: structural zeros become 0. Outputs are stored entry-major (stride 1 along the batch), so
  they may be non-contiguous; feeding one back as an input is the fast path, and ``.contiguous()``
  gives a row-major copy.
* All inputs share one floating dtype and one device, which the outputs inherit.

Semantics follow CasADi's C implementation: comparisons and logic ops return 0.0 / 1.0, ``fmod`` is C
``fmod``, ``remainder`` is C ``remainder``, ``erfinv`` is CasADi's own approximation, and the
subgradients of ``fmin`` / ``fmax`` split evenly at ties as CasADi's derivatives do. Known differences,
all at values that are already NaN: ``fmin`` / ``fmax`` propagate NaN (C ignores a NaN argument), and
``if_else`` is ``torch.where``, so a NaN or infinity in the branch not taken still poisons the
gradient (the value is right).

Interval mode: :meth:`TorchFunction.interval` evaluates a second generated program in which every work
register is a pair (lo, hi) and every operation is its interval extension
(:mod:`toolbox.symbolic.intervals`): it returns bounds of every output over boxes of inputs, batched
like the point program. Where a box reaches a NaN or a pole of some operation, the bounds are NaN.
:func:`~toolbox.symbolic.codegen.interval_operations` lists the operations with an interval rule.

Each call runs one elementwise torch kernel per SX instruction, so throughput grows with the batch.
On a few shared cores, ``torch.set_num_threads(1)`` avoids stalls in torch's intra-op thread pool.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import threading
from collections.abc import Callable, Mapping
from typing import Any

import casadi as ca
import torch

from toolbox.symbolic.codegen import IntervalProgramWriter, PointProgramWriter, load_program

__all__ = ["TorchFunction", "lower", "lower_cached"]


_PROGRAM_COUNTER = itertools.count()


class TorchFunction:
    """A CasADi SX Function lowered to a batched, differentiable torch callable.

    Built by :func:`lower` or :func:`lower_cached`; see the module docstring for shapes and semantics.

    Example:
        >>> x = ca.SX.sym("x", 2)
        >>> twin = lower(ca.Function("f", [x], [ca.sin(x) * x[0]], ["x"], ["y"]))
        >>> twin(torch.zeros(5, 2, dtype=torch.float64)).shape
        torch.Size([5, 2])
    """

    __slots__ = ("_function", "_names_in", "_names_out", "_shapes_in", "_shapes_out", "_matrix_outputs",
                 "_program", "_source", "_constant_values", "_constants", "_interval", "_compiled")

    def __init__(self, function: ca.Function, *, matrix_outputs: bool = False, compile: bool = False) -> None:
        """Lowers ``function``; prefer :func:`lower`, which has the same arguments."""
        f = self._function = _merge_common_subexpressions(_as_sx_function(function))
        self._names_in, self._names_out = tuple(f.name_in()), tuple(f.name_out())
        self._shapes_in = tuple(f.size_in(i) for i in range(f.n_in()))
        self._shapes_out = tuple(f.size_out(i) for i in range(f.n_out()))
        self._matrix_outputs = bool(matrix_outputs)
        program = PointProgramWriter(self._function).write()
        filename = f"<lowered CasADi Function {self._function.name()!r} #{next(_PROGRAM_COUNTER)}>"
        self._program: Callable[..., tuple[torch.Tensor, ...]] = load_program(program, "_program", filename)
        self._compiled = bool(compile)
        if self._compiled:  # fused by inductor on first call; values agree with the eager program to rounding
            self._program = torch.compile(self._program, dynamic=True)
        self._source = program.source
        self._constant_values = program.constants
        self._constants: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}
        self._interval: dict[tuple[frozenset[int], ...], _CompiledInterval] = {}  # by exact positions

    @property
    def function(self) -> ca.Function:
        """The SX Function that was lowered: expanded if an MX Function was given, subexpressions merged."""
        return self._function

    @property
    def source(self) -> str:
        """The generated Python source, one torch operation per SX instruction."""
        return self._source

    @property
    def name(self) -> str:
        """The CasADi Function's name."""
        return self._function.name()

    @property
    def n_in(self) -> int:
        """Number of inputs."""
        return self._function.n_in()

    @property
    def n_out(self) -> int:
        """Number of outputs."""
        return self._function.n_out()

    @property
    def name_in(self) -> tuple[str, ...]:
        """Input names, in positional order."""
        return self._names_in

    @property
    def name_out(self) -> tuple[str, ...]:
        """Output names, in order."""
        return self._names_out

    @property
    def compiled(self) -> bool:
        """Whether the program is fused with ``torch.compile`` (``lower(..., compile=True)``)."""
        return self._compiled

    @property
    def matrix_outputs(self) -> bool:
        """Whether outputs are returned as ``(..., rows, cols)`` instead of ``(..., rows * cols)``."""
        return self._matrix_outputs

    def __reduce__(self):
        """Pickle as the CasADi Function (which pickles) and lower it again on load."""
        return (_relower, (self._function, self._matrix_outputs, self._compiled))

    def __repr__(self) -> str:
        return (f"TorchFunction({self.name!r}, inputs={list(self.name_in)}, outputs={list(self.name_out)}, "
                f"instructions={self._function.n_instructions()})")

    @property
    def interval_source(self) -> str:
        """The generated Python source of the interval program (no input declared exact)."""
        return self._interval_program(tuple(frozenset() for _ in range(self.n_in))).source

    def _interval_program(self, exact: tuple[frozenset[int], ...]) -> "_CompiledInterval":
        if exact not in self._interval:
            writer = IntervalProgramWriter(self._function, exact)
            program = writer.write()
            filename = f"<interval bounds of CasADi Function {self._function.name()!r} #{next(_PROGRAM_COUNTER)}>"
            self._interval[exact] = _CompiledInterval(load_program(program, "_interval_program", filename, writer.rules),
                                                      program.source, program.constants)
        return self._interval[exact]

    def interval(self, *args: Any, as_dict: bool = False, exact: Mapping[str, Any] | None = None,
                 **kwargs: Any) -> Any:
        """Bounds of every output over boxes of inputs, batched: the interval twin.

        Args:
            *args: Inputs in CasADi order, each a pair ``(lo, hi)`` of tensors laid out as for
                :meth:`__call__` (a box per batch element), or one tensor (a degenerate box, lo = hi).
            as_dict: Return ``{output name: (lo, hi)}``.
            exact: ``{input name: entry indices}`` of box inputs whose entries are points (lo = hi there,
                which is checked): expressions of points only are then evaluated as points, which is
                faster and tighter. An input given as one tensor is exact everywhere.
            **kwargs: Inputs by CasADi input name.

        Returns:
            ``(lo, hi)`` for a single output, a tuple of such pairs for several, or a dict: shapes as
            :meth:`__call__`. For every point of the boxes at which the Function is not NaN, each output
            lies in ``[lo, hi]`` (up to floating-point rounding, a few ulps per operation); where a box
            reaches a NaN or a pole of some operation, both bounds are NaN.

        Raises:
            TypeError: An input is missing, duplicated or unknown.
            ValueError: As for :meth:`__call__`, or ``lo > hi`` somewhere, or lo and hi of one input
                have different shapes.
        """
        names = self.name_in
        lo_inputs, hi_inputs, exact_positions = self._interval_inputs(args, kwargs, exact)
        inputs = lo_inputs + hi_inputs
        dtype, device = (inputs[0].dtype, inputs[0].device) if inputs else (torch.float64, torch.device("cpu"))
        for name, hi in zip(names, hi_inputs):
            if hi.dtype != dtype or hi.device != device:
                raise ValueError(f"input '{name}' of '{self.name}': hi is {hi.dtype} on {hi.device}, lo is "
                                 f"{dtype} on {device}")
        try:
            batch_shape = torch.broadcast_shapes(*(x.shape[:-1] for x in inputs))
        except RuntimeError as error:
            raise ValueError(f"batch shapes of the inputs of '{self.name}' do not broadcast") from error
        signature = tuple(frozenset(range(self._function.numel_in(i))) if positions is None else positions
                          for i, positions in enumerate(exact_positions[n] for n in names))
        compiled = self._interval_program(signature)
        constants_key = (dtype, device)
        if constants_key not in compiled.constants:
            compiled.constants[constants_key] = tuple(torch.tensor(v, dtype=dtype, device=device)
                                                      for v in compiled.values)
        pairs = [x for pair in zip(lo_inputs, hi_inputs) for x in pair]
        stacked = compiled.program(compiled.constants[constants_key], dtype, batch_shape, *pairs)
        outputs = []
        for i, (lo, hi) in enumerate(stacked):
            if self._matrix_outputs:
                shape = self._shapes_out[i][::-1]
                lo, hi = (y.unflatten(0, shape).movedim((0, 1), (-1, -2)) for y in (lo, hi))
            else:
                lo, hi = lo.movedim(0, -1), hi.movedim(0, -1)
            outputs.append((lo, hi))
        if as_dict:
            return dict(zip(self.name_out, outputs))
        return outputs[0] if len(outputs) == 1 else tuple(outputs)

    def _interval_inputs(self, args: tuple[Any, ...], kwargs: Mapping[str, Any], exact: Mapping[str, Any] | None
                         ) -> tuple[list[torch.Tensor], list[torch.Tensor], dict[str, frozenset[int] | None]]:
        """The boxes of :meth:`interval`'s inputs, checked: (lows, highs, per input the entries declared exact,
        None for an input given as one tensor, exact everywhere)."""
        names = self.name_in
        values = dict(zip(names, args))
        if len(args) > len(names):
            raise TypeError(f"'{self.name}' takes {len(names)} inputs {list(names)}, got {len(args)} positional")
        for key, value in kwargs.items():
            if key in values:
                raise TypeError(f"input {key!r} of '{self.name}' given twice")
            values[key] = value
        lows, highs = {}, {}
        exact_positions: dict[str, frozenset[int] | None] = {}  # None: every entry
        exact = dict(exact or {})
        unknown = set(exact) - set(names)
        if unknown:
            raise TypeError(f"exact names unknown inputs {sorted(unknown)} of '{self.name}'; inputs are {list(names)}")
        for key, value in values.items():
            if isinstance(value, (tuple, list)):
                if len(value) != 2:
                    raise ValueError(f"input {key!r} of '{self.name}' must be a tensor or a pair (lo, hi), "
                                     f"got a sequence of {len(value)}")
                lows[key], highs[key] = value
                exact_positions[key] = frozenset(int(i) for i in exact.get(key, ()))
            else:
                lows[key] = highs[key] = value
                exact_positions[key] = None  # every entry
        lo_inputs, hi_inputs = self._bind((), lows), self._bind((), highs)
        for name, lo, hi in zip(names, lo_inputs, hi_inputs):
            if lo.shape != hi.shape:
                raise ValueError(f"input '{name}' of '{self.name}': lo and hi have shapes {tuple(lo.shape)} and "
                                 f"{tuple(hi.shape)}; give them one shape")
            if lo is not hi and bool((lo > hi).any()):
                raise ValueError(f"input '{name}' of '{self.name}': lo > hi somewhere; a box needs lo <= hi")
            positions = exact_positions[name]
            if positions:
                index = sorted(positions)
                if index[0] < 0 or index[-1] >= lo.shape[-1]:
                    raise ValueError(f"exact entries of input '{name}' of '{self.name}' must lie in "
                                     f"[0, {lo.shape[-1]}), got {index}")
                if not torch.equal(lo[..., index], hi[..., index]):
                    raise ValueError(f"input '{name}' of '{self.name}': entries {index} are declared exact "
                                     f"but lo != hi there")
        return lo_inputs, hi_inputs, exact_positions

    def __call__(
        self, *args: Any, as_dict: bool = False, **kwargs: Any
    ) -> torch.Tensor | tuple[torch.Tensor, ...] | dict[str, torch.Tensor]:
        """Evaluates the Function on a batch.

        Args:
            *args: Inputs in CasADi order: tensors ``(..., rows * cols)`` (column-major) or, for matrix
                inputs, ``(..., rows, cols)``. Non-tensors are converted with the dtype and device of
                the first tensor input (float64 on the CPU if there is none).
            as_dict: Return ``{output name: tensor}`` instead of a tensor or tuple.
            **kwargs: Inputs by CasADi input name, instead of or after the positional ones.

        Returns:
            The single output tensor, a tuple of output tensors if there are several, or a dict with
            ``as_dict=True``. Each has the broadcast batch shape of the inputs followed by
            ``rows * cols`` (or ``rows, cols`` with ``matrix_outputs``).

        Raises:
            TypeError: An input is missing, duplicated or unknown.
            ValueError: An input has the wrong trailing size, a non-floating dtype, a dtype or device
                unlike the other inputs, or a batch shape that does not broadcast.
        """
        inputs = self._bind(args, kwargs)
        dtype, device = (inputs[0].dtype, inputs[0].device) if inputs else (torch.float64, torch.device("cpu"))
        try:
            batch_shape = torch.broadcast_shapes(*(x.shape[:-1] for x in inputs))
        except RuntimeError as error:
            shapes = ", ".join(f"{n}: {tuple(x.shape[:-1])}" for n, x in zip(self.name_in, inputs))
            raise ValueError(f"batch shapes of the inputs of '{self.name}' do not broadcast ({shapes})") from error
        stacked = self._program(self._constants_for(dtype, device), dtype, batch_shape, *inputs)
        if self._matrix_outputs:  # (cols * rows, ...) → (..., rows, cols)
            outputs = tuple(y.unflatten(0, self._shapes_out[i][::-1]).movedim((0, 1), (-1, -2))
                            for i, y in enumerate(stacked))
        else:
            outputs = tuple(y.movedim(0, -1) for y in stacked)
        if as_dict:
            return dict(zip(self.name_out, outputs))
        return outputs[0] if len(outputs) == 1 else outputs

    def _constants_for(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        key = (dtype, device)
        if key not in self._constants:
            self._constants[key] = tuple(torch.tensor(v, dtype=dtype, device=device) for v in self._constant_values)
        return self._constants[key]

    def _bind(self, args: tuple[Any, ...], kwargs: Mapping[str, Any]) -> list[torch.Tensor]:
        names = self.name_in
        if len(args) > len(names):
            raise TypeError(f"'{self.name}' takes {len(names)} inputs {list(names)}, got {len(args)} positional")
        values = dict(zip(names, args))
        for key, value in kwargs.items():
            if key not in names:
                raise TypeError(f"'{self.name}' has no input named {key!r}; inputs are {list(names)}")
            if key in values:
                raise TypeError(f"input {key!r} of '{self.name}' given twice")
            values[key] = value
        missing = [n for n in names if n not in values]
        if missing:
            raise TypeError(f"'{self.name}' is missing inputs {missing}")
        reference = next((values[n] for n in names if isinstance(values[n], torch.Tensor)), None)
        dtype = reference.dtype if reference is not None else torch.float64
        device = reference.device if reference is not None else torch.device("cpu")
        return [self._flat_input(i, names[i], values[names[i]], dtype, device) for i in range(len(names))]

    def _flat_input(
        self, index: int, name: str, value: Any, dtype: torch.dtype, device: torch.device
    ) -> torch.Tensor:
        x = value if isinstance(value, torch.Tensor) else torch.as_tensor(value, dtype=dtype, device=device)
        if not x.is_floating_point():
            raise ValueError(f"input '{name}' of '{self.name}' must be a floating tensor, got {x.dtype}")
        if x.dtype != dtype or x.device != device:
            raise ValueError(f"input '{name}' of '{self.name}' is {x.dtype} on {x.device}, "
                             f"but the first tensor input is {dtype} on {device}; give all inputs one dtype and device")
        rows, cols = self._shapes_in[index]
        if x.ndim == 0 and rows * cols == 1:
            return x.reshape(1)
        if x.ndim >= 1 and x.shape[-1] == rows * cols:
            return x
        if rows > 1 and cols > 1 and x.ndim >= 2 and tuple(x.shape[-2:]) == (rows, cols):
            return x.transpose(-1, -2).reshape(*x.shape[:-2], rows * cols)  # column-major, as CasADi
        raise ValueError(f"input '{name}' of '{self.name}' expects last dimension {rows * cols} "
                         f"(CasADi shape ({rows}, {cols}), flattened column-major), got shape {tuple(x.shape)}")


@dataclasses.dataclass
class _CompiledInterval:
    """The interval program of one TorchFunction, its constants, and their tensors per dtype and device."""

    program: Callable[..., tuple[tuple[torch.Tensor, torch.Tensor], ...]]
    source: str
    values: tuple[float, ...]
    constants: dict = dataclasses.field(default_factory=dict)


def _check_is_function(function: Any) -> None:
    if not isinstance(function, ca.Function):
        raise TypeError(f"lower expects a casadi.Function, got {type(function).__name__}")


def _as_sx_function(function: ca.Function) -> ca.Function:
    _check_is_function(function)
    if function.is_a("SXFunction"):
        return function
    try:
        expanded = function.expand()
    except RuntimeError as error:
        raise TypeError(f"CasADi Function '{function.name()}' is not an SX Function and cannot be expanded "
                        f"to one: {error}") from error
    if not expanded.is_a("SXFunction"):
        raise TypeError(f"CasADi Function '{function.name()}' did not expand to an SX Function")
    return expanded


def _merge_common_subexpressions(function: ca.Function) -> ca.Function:
    """Rebuilds an SX Function with CasADi's ``cse`` option; identical expressions give identical values."""
    symbols = function.sx_in()
    try:
        return ca.Function(function.name(), symbols, function.call(symbols), function.name_in(),
                           function.name_out(), {"cse": True})
    except RuntimeError:  # a CasADi without the option
        return function


def _relower(function: ca.Function, matrix_outputs: bool, compile: bool = False) -> "TorchFunction":
    return TorchFunction(function, matrix_outputs=matrix_outputs, compile=compile)


def lower(function: ca.Function, *, matrix_outputs: bool = False, compile: bool = False) -> TorchFunction:
    """Lowers a CasADi Function to a batched torch callable.

    Args:
        function: An SX Function, or an MX Function that ``expand()`` turns into one.
        matrix_outputs: Return each output as ``(..., rows, cols)`` instead of ``(..., rows * cols)``
            flattened column-major.
        compile: Fuse the generated program with ``torch.compile`` (CPU: C++ via inductor). The first call
            takes tens of seconds; later calls on large batches are about 10–25× faster; values agree
            with the eager program to float rounding. The interval mode is never compiled.

    Returns:
        The lowered function.

    Raises:
        TypeError: ``function`` is not a CasADi Function or cannot be expanded to an SX Function.
        NotImplementedError: The algorithm uses an operation without a torch translation; the message
            names it (e.g. ``OP_CALL``).
    """
    return TorchFunction(function, matrix_outputs=matrix_outputs, compile=compile)


_CACHE: collections.OrderedDict[tuple[int, bool], tuple[ca.Function, TorchFunction]] = collections.OrderedDict()
_CACHE_SIZE = 256
_CACHE_LOCK = threading.Lock()


def lower_cached(function: ca.Function, *, matrix_outputs: bool = False) -> TorchFunction:
    """Like :func:`lower`, but returns the earlier result for the same CasADi Function object.

    The cache is keyed by CasADi's object identity (two Python handles to one Function share an entry),
    keeps the 256 most recently used lowerings, and holds a reference to each Function it keys.

    Args:
        function: As for :func:`lower`.
        matrix_outputs: As for :func:`lower`.

    Returns:
        The lowered function, shared between callers.
    """
    _check_is_function(function)
    key = (function.__hash__(), bool(matrix_outputs))
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key][1]
    lowered = lower(function, matrix_outputs=matrix_outputs)
    with _CACHE_LOCK:
        _CACHE[key] = (function, lowered)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return lowered
