"""The one CasADi → torch lowering: an SX ``Function`` becomes a batched, differentiable torch callable.

:func:`lower` rebuilds the Function with CasADi's common-subexpression elimination, walks its SX
algorithm once (``instruction_id`` / ``instruction_input`` / ``instruction_output`` /
``instruction_constant``) and generates straight-line Python source (kept as ``TorchFunction.source``)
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
:func:`interval_operations` lists the operations with an interval rule.

Each call runs one elementwise torch kernel per SX instruction, so throughput grows with the batch.
On a few shared cores, ``torch.set_num_threads(1)`` avoids stalls in torch's intra-op thread pool.
"""

from __future__ import annotations

import builtins
import collections
import dataclasses
import itertools
import linecache
import math
import threading
from collections.abc import Callable, Mapping
from typing import Any

import casadi as ca
import torch

from toolbox.symbolic.intervals import INTERVAL_RULES, interval_rule

__all__ = ["TorchFunction", "lower", "lower_cached", "supported_operations", "interval_operations"]


@dataclasses.dataclass(frozen=True)
class _OperationTemplate:
    """How one CasADi operation is written in the generated source."""

    expression: str  # Python expression; {0}, {1} are the operands
    operands: str  # one kind per operand: f float (literal ok), F float tensor, b bool tensor, t either tensor
    returns_bool: bool = False  # the expression is a bool tensor; converted to 0.0 / 1.0 where a float is needed


def _unary(torch_function: str) -> _OperationTemplate:
    return _OperationTemplate(f"torch.{torch_function}({{0}})", "F")


def _binary(torch_function: str) -> _OperationTemplate:
    return _OperationTemplate(f"torch.{torch_function}({{0}}, {{1}})", "FF")


def _comparison(operator: str) -> _OperationTemplate:
    return _OperationTemplate(f"{{0}} {operator} {{1}}", "ff", returns_bool=True)


# Keyed by CasADi OP_* name; OP_INPUT, OP_OUTPUT, OP_CONST and OP_ASSIGN are handled by the translator.
_OPERATION_TEMPLATES: dict[str, _OperationTemplate] = {
    "OP_ADD": _OperationTemplate("{0} + {1}", "ff"),
    "OP_SUB": _OperationTemplate("{0} - {1}", "ff"),
    "OP_MUL": _OperationTemplate("{0} * {1}", "ff"),
    "OP_DIV": _OperationTemplate("{0} / {1}", "ff"),
    "OP_NEG": _OperationTemplate("-{0}", "F"),
    "OP_TWICE": _OperationTemplate("{0} + {0}", "F"),
    "OP_SQ": _OperationTemplate("{0} * {0}", "F"),
    "OP_INV": _OperationTemplate("1.0 / {0}", "F"),
    "OP_POW": _OperationTemplate("{0} ** {1}", "ff"),
    "OP_CONSTPOW": _OperationTemplate("{0} ** {1}", "ff"),
    "OP_ERFINV": _OperationTemplate("_erfinv({0})", "F"),  # CasADi's approximation, not torch.erfinv
    **{f"OP_{name.upper()}": _unary(name) for name in (  # CasADi and torch share these names
        "sqrt", "exp", "log", "expm1", "log1p", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh",
        "tanh", "asinh", "acosh", "atanh", "erf", "floor", "ceil", "sign")},
    "OP_FABS": _unary("abs"),
    "OP_ATAN2": _binary("atan2"),  # operands (y, x), as casadi.atan2(y, x)
    "OP_HYPOT": _binary("hypot"),
    "OP_FMIN": _binary("minimum"),  # not torch.fmin: its gradient does not split at ties like CasADi's
    "OP_FMAX": _binary("maximum"),
    "OP_FMOD": _OperationTemplate("torch.fmod({0}, {1})", "Ff"),
    "OP_COPYSIGN": _OperationTemplate("torch.copysign({0}, {1})", "Ff"),
    "OP_REMAINDER": _OperationTemplate("_remainder({0}, {1})", "FF"),
    "OP_LT": _comparison("<"),
    "OP_LE": _comparison("<="),
    "OP_EQ": _comparison("=="),
    "OP_NE": _comparison("!="),
    "OP_NOT": _OperationTemplate("torch.logical_not({0})", "t", returns_bool=True),
    "OP_AND": _OperationTemplate("torch.logical_and({0}, {1})", "tt", returns_bool=True),
    "OP_OR": _OperationTemplate("torch.logical_or({0}, {1})", "tt", returns_bool=True),
    "OP_IF_ELSE_ZERO": _OperationTemplate("torch.where({0}, {1}, 0.0)", "bF"),
}

_OPERATION_NAMES: dict[int, str] = {
    getattr(ca, name): name for name in dir(ca) if name.startswith("OP_") and isinstance(getattr(ca, name), int)
}


def supported_operations() -> frozenset[str]:
    """The CasADi ``OP_*`` names that :func:`lower` translates, among those the installed CasADi defines.

    Returns:
        Operation names such as ``"OP_SIN"``, including the structural ``OP_INPUT``, ``OP_OUTPUT``,
        ``OP_CONST`` and ``OP_ASSIGN``.
    """
    structural = {"OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_ASSIGN"}
    return frozenset(name for name in _OPERATION_NAMES.values() if name in _OPERATION_TEMPLATES or name in structural)


def interval_operations() -> frozenset[str]:
    """The ``OP_*`` names that :meth:`TorchFunction.interval` bounds, among those :func:`lower` translates.

    Returns:
        Operation names, including the structural ``OP_INPUT``, ``OP_OUTPUT``, ``OP_CONST`` and
        ``OP_ASSIGN``. Equal to :func:`supported_operations` unless an operation lacks an interval rule.
    """
    with_rule = set(INTERVAL_RULES) | {"OP_ERFINV", "OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_ASSIGN"}
    return frozenset(name for name in supported_operations() if name in with_rule)


def _remainder(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """C ``remainder``: x - n y with n = x / y rounded half to even, computed exactly from ``fmod``."""
    r = torch.fmod(x, y)  # x - q y, q = trunc(x / y), exact
    abs_y = torch.abs(y)
    abs_r = torch.abs(r)
    q_is_odd = torch.abs(torch.fmod(x, y + y)) >= abs_y
    shift = (abs_r > 0.5 * abs_y) | ((abs_r == 0.5 * abs_y) & q_is_odd)
    return torch.where(shift, r - torch.copysign(abs_y, r), r)  # exact by Sterbenz's lemma


class _CasadiErfinv(torch.autograd.Function):
    """CasADi's own ``erfinv`` (``calculus.hpp``), which is within ~3e-8 of the exact inverse; replicated
    so that twins agree. Its derivative is CasADi's: d erfinv(x) / dx = √π / 2 · exp(erfinv(x)²)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        z = x * x
        central = x * (((-0.140543331 * z + 0.914624893) * z - 1.645349621) * z + 0.886226899) / (
            (((-0.329097515 * z + 0.012229801) * z + 1.442710462) * z - 2.118377725) * z + 1.0)
        upper, lower = torch.sqrt(-torch.log((1.0 - x) / 2.0)), torch.sqrt(-torch.log((1.0 + x) / 2.0))
        upper = (((1.641345311 * upper + 3.429567803) * upper - 1.624906493) * upper - 1.970840454) / (
            (1.637067800 * upper + 3.543889200) * upper + 1.0)
        lower = -(((1.641345311 * lower + 3.429567803) * lower - 1.624906493) * lower - 1.970840454) / (
            (1.637067800 * lower + 3.543889200) * lower + 1.0)
        y = torch.where(x < 0.7, central, upper)
        for _ in range(2):  # Newton polish, as CasADi: only for x >= -0.7
            y = y - (torch.erf(y) - x) / (2.0 / math.sqrt(math.pi) * torch.exp(-y * y))
        y = torch.where(x < -0.7, lower, y)
        y = torch.where(x >= 1, torch.where(x == 1, math.inf, math.nan), y)
        return torch.where(x <= -1, torch.where(x == -1, -math.inf, math.nan), y)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return grad * (math.sqrt(math.pi) / 2.0 * torch.exp(y * y))


@dataclasses.dataclass(frozen=True)
class _Program:
    """Generated source of one lowered Function and the constants it loads as 0-d tensors."""

    source: str
    constants: tuple[float, ...]


class _SourceWriter:
    """Translates an SX Function's instruction list into the source of ``_program``.

    Work register ``r`` of the SX algorithm is the Python local ``w{r}``, so CasADi's register reuse
    carries over. A register holding a constant emits no code: the constant is inlined as a float
    literal or loaded as a 0-d tensor ``_k{j}``. A register holding a comparison stays a bool tensor
    until a float is needed.
    """

    def __init__(self, function: ca.Function) -> None:
        self._function = function
        self._lines: list[str] = []
        self._constants: list[float] = []
        self._constant_index: dict[str, int] = {}
        self._literals: dict[int, float] = {}  # register → the constant it holds
        self._booleans: set[int] = set()  # registers holding a bool tensor

    def _constant_tensor(self, value: float) -> str:
        key = repr(value)  # distinguishes -0.0 from 0.0
        if key not in self._constant_index:
            self._constant_index[key] = len(self._constants)
            self._constants.append(value)
        return f"_k{self._constant_index[key]}"

    def _operand(self, register: int, kind: str) -> tuple[str, bool]:
        """The source text of one operand of the given kind, and whether it is a tensor."""
        if register in self._literals:
            value = self._literals[register]
            if kind == "f" and math.isfinite(value):
                text = repr(value)
                return (f"({text})" if text.startswith("-") else text), False
            tensor = self._constant_tensor(value)
            return (f"({tensor} != 0)" if kind == "b" else tensor), True
        name = f"w{register}"
        if register in self._booleans:
            return (name if kind in "bt" else f"{name}.to(_dtype)"), True
        return (f"({name} != 0)" if kind == "b" else name), True

    def _set(self, register: int, expression: str, *, is_bool: bool = False) -> None:
        self._lines.append(f"w{register} = {expression}")
        self._literals.pop(register, None)
        if is_bool:
            self._booleans.add(register)
        else:
            self._booleans.discard(register)

    def write(self) -> _Program:
        """Returns the generated program; raises NotImplementedError on an unsupported operation."""
        f = self._function
        dense_in = [f.sparsity_in(i).find() for i in range(f.n_in())]
        dense_out = [f.sparsity_out(i).find() for i in range(f.n_out())]
        elements: list[dict[int, str]] = [{} for _ in range(f.n_out())]  # dense position → tensor source
        for k in range(f.n_instructions()):
            code = f.instruction_id(k)
            name = _OPERATION_NAMES.get(code, f"<operation code {code}>")
            if name == "OP_INPUT":
                input_index, nonzero = f.instruction_input(k)
                self._set(f.instruction_output(k)[0], f"x{input_index}_{dense_in[input_index][nonzero]}")
            elif name == "OP_OUTPUT":
                output_index, nonzero = f.instruction_output(k)
                position = dense_out[output_index][nonzero]
                value, is_tensor = self._operand(f.instruction_input(k)[0], "F")
                if value.startswith("w"):  # the register may be reused before the outputs are stacked
                    self._lines.append(f"y{output_index}_{position} = {value}")
                    value = f"y{output_index}_{position}"
                elements[output_index][position] = value
            elif name == "OP_CONST":
                register = f.instruction_output(k)[0]
                self._literals[register] = float(f.instruction_constant(k))
                self._booleans.discard(register)
            elif name == "OP_ASSIGN":
                source, register = f.instruction_input(k)[0], f.instruction_output(k)[0]
                if source in self._literals:
                    self._literals[register] = self._literals[source]
                    self._booleans.discard(register)
                else:
                    self._set(register, f"w{source}", is_bool=source in self._booleans)
            elif name in _OPERATION_TEMPLATES:
                template = _OPERATION_TEMPLATES[name]
                registers = f.instruction_input(k)[: len(template.operands)]
                operands = [self._operand(r, kind) for r, kind in zip(registers, template.operands)]
                if not any(is_tensor for _, is_tensor in operands):  # keep every result a tensor
                    operands[0] = (self._constant_tensor(self._literals[registers[0]]), True)
                expression = template.expression.format(*(text for text, _ in operands))
                self._set(f.instruction_output(k)[0], expression, is_bool=template.returns_bool)
            else:
                hint = "; inline the call (build the called Function without never_inline)" if name == "OP_CALL" else ""
                raise NotImplementedError(
                    f"unsupported CasADi operation {name} in function '{f.name()}' (instruction {k}); "
                    f"see toolbox.symbolic.lowering.supported_operations(){hint}"
                )
        return self._assemble([self._output_expression(i, elements[i]) for i in range(f.n_out())])

    def _output_expression(self, output_index: int, elements: dict[int, str]) -> str:
        """Stacks one output's dense entries, column-major, along a new leading dimension."""
        size = self._function.numel_out(output_index)
        if size == 0:
            return f"{self._constant_tensor(0.0)}.new_zeros((0, *_batch_shape))"
        entries = (elements.get(position) or self._constant_tensor(0.0) for position in range(size))
        return "torch.stack((" + "".join(f"{entry}.expand(_batch_shape), " for entry in entries) + "))"

    def _assemble(self, returns: list[str]) -> _Program:
        f = self._function
        lines = [f"def _program(_k, _dtype, _batch_shape, {''.join(f'x{i}, ' for i in range(f.n_in()))}):"]
        lines.append(f'    """Generated from CasADi Function {f.name()!r} ({f.n_instructions()} instructions)."""')
        if self._constants:
            lines.append(f"    {''.join(f'_k{j}, ' for j in range(len(self._constants)))}= _k")
        for i in range(f.n_in()):
            if f.numel_in(i):
                lines.append(f"    {''.join(f'x{i}_{p}, ' for p in range(f.numel_in(i)))}= x{i}.unbind(-1)")
        lines.extend(f"    {line}" for line in self._lines)
        lines.append(f"    return ({''.join(f'{r}, ' for r in returns)})")
        return _Program("\n".join(lines) + "\n", tuple(self._constants))


class _IntervalWriter:
    """Translates an SX Function's instruction list into the source of ``_interval_program``.

    Work register ``r`` is the pair of Python locals ``l{r}``, ``h{r}`` (lower and upper bound), or, when
    it depends only on inputs declared exact (points, lo = hi) and constants, the single local ``p{r}``
    computed by the point program's own expression; a register holding a constant is the 0-d tensor
    ``_k{j}``. Each other operation calls its interval rule ``_rule_OP_*``
    (:mod:`toolbox.symbolic.intervals`), except a product or quotient by a constant, written inline.
    """

    def __init__(self, function: ca.Function, exact: tuple[frozenset[int], ...]) -> None:
        self._function = function
        self._exact_inputs = exact  # per input, the dense positions that are points
        self._lines: list[str] = []
        self._constants: list[float] = []
        self._constant_index: dict[str, int] = {}
        self._literals: dict[int, float] = {}  # register → the constant it holds
        self._exact: set[int] = set()  # registers holding a point value p{r}
        self.rules: set[str] = set()

    def _constant_tensor(self, value: float) -> str:
        key = repr(value)
        if key not in self._constant_index:
            self._constant_index[key] = len(self._constants)
            self._constants.append(value)
        return f"_k{self._constant_index[key]}"

    def _is_point(self, register: int) -> bool:
        return register in self._literals or register in self._exact

    def _point(self, register: int) -> str:
        return self._constant_tensor(self._literals[register]) if register in self._literals else f"p{register}"

    def _bounds(self, register: int) -> tuple[str, str]:
        if self._is_point(register):
            point = self._point(register)
            return point, point
        return f"l{register}", f"h{register}"

    def _set_bounds(self, register: int, lo: str, hi: str) -> None:
        self._lines.append(f"l{register}, h{register} = {lo}, {hi}")
        self._literals.pop(register, None)
        self._exact.discard(register)

    def _set_point(self, register: int, expression: str) -> None:
        self._lines.append(f"p{register} = {expression}")
        self._literals.pop(register, None)
        self._exact.add(register)

    def _operation(self, name: str, registers: list[int], output: int) -> None:
        template = _OPERATION_TEMPLATES[name]
        if all(self._is_point(r) for r in registers):  # the point program's expression, as a float
            texts = [f"({self._point(r)} != 0)" if kind == "b" else self._point(r)
                     for r, kind in zip(registers, template.operands)]
            expression = template.expression.format(*texts)
            self._set_point(output, f"({expression}).to(_dtype)" if template.returns_bool else expression)
            return
        if name in ("OP_MUL", "OP_DIV") and registers[-1] in self._literals and math.isfinite(
                self._literals[registers[-1]]) and (name == "OP_MUL" or self._literals[registers[-1]] != 0):
            k = self._constant_tensor(self._literals[registers[-1]])
            lo, hi = self._bounds(registers[0])
            op = "*" if name == "OP_MUL" else "/"
            first, second = (lo, hi) if self._literals[registers[-1]] >= 0 else (hi, lo)
            self._set_bounds(output, f"{first} {op} {k}", f"{second} {op} {k}")
            return
        if name == "OP_MUL" and registers[0] in self._literals and math.isfinite(self._literals[registers[0]]):
            k = self._constant_tensor(self._literals[registers[0]])
            lo, hi = self._bounds(registers[1])
            first, second = (lo, hi) if self._literals[registers[0]] >= 0 else (hi, lo)
            self._set_bounds(output, f"{k} * {first}", f"{k} * {second}")
            return
        self.rules.add(name)
        operands = ", ".join(text for r in registers for text in self._bounds(r))
        self._lines.append(f"l{output}, h{output} = _rule_{name}({operands})")
        self._literals.pop(output, None)
        self._exact.discard(output)

    def write(self) -> _Program:
        """Returns the generated program; raises NotImplementedError on an operation without a rule."""
        f = self._function
        dense_in = [f.sparsity_in(i).find() for i in range(f.n_in())]
        dense_out = [f.sparsity_out(i).find() for i in range(f.n_out())]
        elements: list[dict[int, tuple[str, str]]] = [{} for _ in range(f.n_out())]
        available = interval_operations()
        for k in range(f.n_instructions()):
            code = f.instruction_id(k)
            name = _OPERATION_NAMES.get(code, f"<operation code {code}>")
            if name == "OP_INPUT":
                input_index, nonzero = f.instruction_input(k)
                register, position = f.instruction_output(k)[0], dense_in[input_index][nonzero]
                if position in self._exact_inputs[input_index]:
                    self._set_point(register, f"xl{input_index}_{position}")
                else:
                    self._set_bounds(register, f"xl{input_index}_{position}", f"xh{input_index}_{position}")
            elif name == "OP_OUTPUT":
                output_index, nonzero = f.instruction_output(k)
                position = dense_out[output_index][nonzero]
                register = f.instruction_input(k)[0]
                if register in self._literals:
                    point = self._point(register)
                    elements[output_index][position] = (point, point)
                    continue
                target = f"y{output_index}_{position}"  # the register may be reused before the outputs are stacked
                if register in self._exact:
                    self._lines.append(f"{target} = p{register}")
                    elements[output_index][position] = (target, target)
                else:
                    self._lines.append(f"l{target}, h{target} = l{register}, h{register}")
                    elements[output_index][position] = (f"l{target}", f"h{target}")
            elif name == "OP_CONST":
                register = f.instruction_output(k)[0]
                self._literals[register] = float(f.instruction_constant(k))
                self._exact.discard(register)
            elif name == "OP_ASSIGN":
                source, register = f.instruction_input(k)[0], f.instruction_output(k)[0]
                if source in self._literals:
                    self._literals[register] = self._literals[source]
                    self._exact.discard(register)
                elif source in self._exact:
                    self._set_point(register, f"p{source}")
                else:
                    self._set_bounds(register, f"l{source}", f"h{source}")
            elif name in _OPERATION_TEMPLATES and name in available:
                n_operands = len(_OPERATION_TEMPLATES[name].operands)
                self._operation(name, list(f.instruction_input(k)[:n_operands]), f.instruction_output(k)[0])
            else:
                raise NotImplementedError(
                    f"no interval rule for CasADi operation {name} in function '{f.name()}' (instruction {k}); "
                    f"see toolbox.symbolic.lowering.interval_operations()"
                )
        returns = []
        for i in range(f.n_out()):
            size = f.numel_out(i)
            if size == 0:
                empty = f"{self._constant_tensor(0.0)}.new_zeros((0, *_batch_shape))"
                returns.append(f"({empty}, {empty})")
                continue
            entries = [elements[i].get(p) or (self._constant_tensor(0.0),) * 2 for p in range(size)]
            stacks = ["torch.stack((" + "".join(f"{e[j]}.expand(_batch_shape), " for e in entries) + "))"
                      for j in (0, 1)]
            returns.append(f"({stacks[0]}, {stacks[1]})")
        lines = [f"def _interval_program(_k, _dtype, _batch_shape, "
                 f"{''.join(f'xl{i}, xh{i}, ' for i in range(f.n_in()))}):"]
        lines.append(f'    """Interval bounds of CasADi Function {f.name()!r} ({f.n_instructions()} instructions)."""')
        if self._constants:
            lines.append(f"    {''.join(f'_k{j}, ' for j in range(len(self._constants)))}= _k")
        for i in range(f.n_in()):
            if f.numel_in(i):
                for side in "lh":
                    lines.append(f"    {''.join(f'x{side}{i}_{p}, ' for p in range(f.numel_in(i)))}= x{side}{i}.unbind(-1)")
        lines.extend(f"    {line}" for line in self._lines)
        lines.append(f"    return ({''.join(f'{r}, ' for r in returns)})")
        return _Program("\n".join(lines) + "\n", tuple(self._constants))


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
        program = _SourceWriter(self._function).write()
        filename = f"<lowered CasADi Function {self._function.name()!r} #{next(_PROGRAM_COUNTER)}>"
        linecache.cache[filename] = (len(program.source), None, program.source.splitlines(True), filename)
        namespace: dict[str, Any] = {"torch": torch, "_remainder": _remainder, "_erfinv": _CasadiErfinv.apply}
        exec(builtins.compile(program.source, filename, "exec"), namespace)  # `compile` is the argument here
        self._program: Callable[..., tuple[torch.Tensor, ...]] = namespace["_program"]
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
            writer = _IntervalWriter(self._function, exact)
            program = writer.write()
            filename = f"<interval bounds of CasADi Function {self._function.name()!r} #{next(_PROGRAM_COUNTER)}>"
            linecache.cache[filename] = (len(program.source), None, program.source.splitlines(True), filename)
            namespace: dict[str, Any] = {"torch": torch, "_remainder": _remainder, "_erfinv": _CasadiErfinv.apply}
            for name in writer.rules:
                namespace[f"_rule_{name}"] = interval_rule(name, erfinv=_CasadiErfinv.apply)
            exec(compile(program.source, filename, "exec"), namespace)
            self._interval[exact] = _CompiledInterval(namespace["_interval_program"], program.source,
                                                      program.constants)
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
