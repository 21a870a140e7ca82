"""The code generators of the lowering (:mod:`toolbox.symbolic.lowering`): an SX Function's algorithm as Python source.

:class:`PointProgramWriter` writes the point program, one elementwise torch call per SX instruction;
:class:`IntervalProgramWriter` writes the interval program, in which every work register is a pair (lo, hi) and
every operation its interval extension (:mod:`toolbox.symbolic.intervals`). :data:`OPERATION_TEMPLATES` says how
each CasADi operation is written; :func:`supported_operations` and :func:`interval_operations` list the
operations each program translates, and :func:`load_program` compiles a generated program. The semantics
(CasADi's C implementation, its ``erfinv`` and ``remainder``) are described in :mod:`toolbox.symbolic.lowering`.
"""

from __future__ import annotations

import builtins
import dataclasses
import linecache
import math
from typing import Any

import casadi as ca
import torch

from toolbox.symbolic.intervals import INTERVAL_RULES, interval_rule

__all__ = ["OPERATION_TEMPLATES", "OPERATION_NAMES", "supported_operations", "interval_operations", "c_remainder",
           "CasadiErfinv", "Program", "PointProgramWriter", "IntervalProgramWriter", "load_program"]


@dataclasses.dataclass(frozen=True)
class OperationTemplate:
    """How one CasADi operation is written in the generated source."""

    expression: str  # Python expression; {0}, {1} are the operands
    operands: str  # one kind per operand: f float (literal ok), F float tensor, b bool tensor, t either tensor
    returns_bool: bool = False  # the expression is a bool tensor; converted to 0.0 / 1.0 where a float is needed


def _unary(torch_function: str) -> OperationTemplate:
    return OperationTemplate(f"torch.{torch_function}({{0}})", "F")


def _binary(torch_function: str) -> OperationTemplate:
    return OperationTemplate(f"torch.{torch_function}({{0}}, {{1}})", "FF")


def _comparison(operator: str) -> OperationTemplate:
    return OperationTemplate(f"{{0}} {operator} {{1}}", "ff", returns_bool=True)


# Keyed by CasADi OP_* name; OP_INPUT, OP_OUTPUT, OP_CONST and OP_ASSIGN are handled by the translator.
OPERATION_TEMPLATES: dict[str, OperationTemplate] = {
    "OP_ADD": OperationTemplate("{0} + {1}", "ff"),
    "OP_SUB": OperationTemplate("{0} - {1}", "ff"),
    "OP_MUL": OperationTemplate("{0} * {1}", "ff"),
    "OP_DIV": OperationTemplate("{0} / {1}", "ff"),
    "OP_NEG": OperationTemplate("-{0}", "F"),
    "OP_TWICE": OperationTemplate("{0} + {0}", "F"),
    "OP_SQ": OperationTemplate("{0} * {0}", "F"),
    "OP_INV": OperationTemplate("1.0 / {0}", "F"),
    "OP_POW": OperationTemplate("{0} ** {1}", "ff"),
    "OP_CONSTPOW": OperationTemplate("{0} ** {1}", "ff"),
    "OP_ERFINV": OperationTemplate("_erfinv({0})", "F"),  # CasADi's approximation, not torch.erfinv
    **{f"OP_{name.upper()}": _unary(name) for name in (  # CasADi and torch share these names
        "sqrt", "exp", "log", "expm1", "log1p", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh",
        "tanh", "asinh", "acosh", "atanh", "erf", "floor", "ceil", "sign")},
    "OP_FABS": _unary("abs"),
    "OP_ATAN2": _binary("atan2"),  # operands (y, x), as casadi.atan2(y, x)
    "OP_HYPOT": _binary("hypot"),
    "OP_FMIN": _binary("minimum"),  # not torch.fmin: its gradient does not split at ties like CasADi's
    "OP_FMAX": _binary("maximum"),
    "OP_FMOD": OperationTemplate("torch.fmod({0}, {1})", "Ff"),
    "OP_COPYSIGN": OperationTemplate("torch.copysign({0}, {1})", "Ff"),
    "OP_REMAINDER": OperationTemplate("_remainder({0}, {1})", "FF"),
    "OP_LT": _comparison("<"),
    "OP_LE": _comparison("<="),
    "OP_EQ": _comparison("=="),
    "OP_NE": _comparison("!="),
    "OP_NOT": OperationTemplate("torch.logical_not({0})", "t", returns_bool=True),
    "OP_AND": OperationTemplate("torch.logical_and({0}, {1})", "tt", returns_bool=True),
    "OP_OR": OperationTemplate("torch.logical_or({0}, {1})", "tt", returns_bool=True),
    "OP_IF_ELSE_ZERO": OperationTemplate("torch.where({0}, {1}, 0.0)", "bF"),
}

OPERATION_NAMES: dict[int, str] = {
    getattr(ca, name): name for name in dir(ca) if name.startswith("OP_") and isinstance(getattr(ca, name), int)
}


def supported_operations() -> frozenset[str]:
    """The CasADi ``OP_*`` names that :func:`lower` translates, among those the installed CasADi defines.

    Returns:
        Operation names such as ``"OP_SIN"``, including the structural ``OP_INPUT``, ``OP_OUTPUT``,
        ``OP_CONST`` and ``OP_ASSIGN``.
    """
    structural = {"OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_ASSIGN"}
    return frozenset(name for name in OPERATION_NAMES.values() if name in OPERATION_TEMPLATES or name in structural)


def interval_operations() -> frozenset[str]:
    """The ``OP_*`` names that :meth:`TorchFunction.interval` bounds, among those :func:`lower` translates.

    Returns:
        Operation names, including the structural ``OP_INPUT``, ``OP_OUTPUT``, ``OP_CONST`` and
        ``OP_ASSIGN``. Equal to :func:`supported_operations` unless an operation lacks an interval rule.
    """
    with_rule = set(INTERVAL_RULES) | {"OP_ERFINV", "OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_ASSIGN"}
    return frozenset(name for name in supported_operations() if name in with_rule)


def c_remainder(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """C ``remainder``: x - n y with n = x / y rounded half to even, computed exactly from ``fmod``."""
    r = torch.fmod(x, y)  # x - q y, q = trunc(x / y), exact
    abs_y = torch.abs(y)
    abs_r = torch.abs(r)
    q_is_odd = torch.abs(torch.fmod(x, y + y)) >= abs_y
    shift = (abs_r > 0.5 * abs_y) | ((abs_r == 0.5 * abs_y) & q_is_odd)
    return torch.where(shift, r - torch.copysign(abs_y, r), r)  # exact by Sterbenz's lemma


class CasadiErfinv(torch.autograd.Function):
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
class Program:
    """Generated source of one lowered Function (its point or interval program) and the constants it loads as 0-d
    tensors."""

    source: str
    constants: tuple[float, ...]


class PointProgramWriter:
    """Translates an SX Function's instruction list into the source of ``_program``, the point program.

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

    def write(self) -> Program:
        """Returns the generated program; raises NotImplementedError on an unsupported operation."""
        f = self._function
        dense_in = [f.sparsity_in(i).find() for i in range(f.n_in())]
        dense_out = [f.sparsity_out(i).find() for i in range(f.n_out())]
        elements: list[dict[int, str]] = [{} for _ in range(f.n_out())]  # dense position → tensor source
        for k in range(f.n_instructions()):
            code = f.instruction_id(k)
            name = OPERATION_NAMES.get(code, f"<operation code {code}>")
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
            elif name in OPERATION_TEMPLATES:
                template = OPERATION_TEMPLATES[name]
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
                    f"see toolbox.symbolic.codegen.supported_operations(){hint}"
                )
        return self._assemble([self._output_expression(i, elements[i]) for i in range(f.n_out())])

    def _output_expression(self, output_index: int, elements: dict[int, str]) -> str:
        """Stacks one output's dense entries, column-major, along a new leading dimension."""
        size = self._function.numel_out(output_index)
        if size == 0:
            return f"{self._constant_tensor(0.0)}.new_zeros((0, *_batch_shape))"
        entries = (elements.get(position) or self._constant_tensor(0.0) for position in range(size))
        return "torch.stack((" + "".join(f"{entry}.expand(_batch_shape), " for entry in entries) + "))"

    def _assemble(self, returns: list[str]) -> Program:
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
        return Program("\n".join(lines) + "\n", tuple(self._constants))


class IntervalProgramWriter:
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
        template = OPERATION_TEMPLATES[name]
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

    def write(self) -> Program:
        """Returns the generated program; raises NotImplementedError on an operation without a rule."""
        f = self._function
        dense_in = [f.sparsity_in(i).find() for i in range(f.n_in())]
        dense_out = [f.sparsity_out(i).find() for i in range(f.n_out())]
        elements: list[dict[int, tuple[str, str]]] = [{} for _ in range(f.n_out())]
        available = interval_operations()
        for k in range(f.n_instructions()):
            code = f.instruction_id(k)
            name = OPERATION_NAMES.get(code, f"<operation code {code}>")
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
                elements[output_index][position] = self._output(f.instruction_input(k)[0], output_index, position)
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
            elif name in OPERATION_TEMPLATES and name in available:
                n_operands = len(OPERATION_TEMPLATES[name].operands)
                self._operation(name, list(f.instruction_input(k)[:n_operands]), f.instruction_output(k)[0])
            else:
                raise NotImplementedError(
                    f"no interval rule for CasADi operation {name} in function '{f.name()}' (instruction {k}); "
                    f"see toolbox.symbolic.codegen.interval_operations()"
                )
        return self._assemble([self._output_expression(i, elements[i]) for i in range(f.n_out())])

    def _output(self, register: int, output_index: int, position: int) -> tuple[str, str]:
        """The (lo, hi) source of one output entry, copied out of ``register`` (which may be reused before the
        outputs are stacked)."""
        if register in self._literals:
            point = self._point(register)
            return point, point
        target = f"y{output_index}_{position}"
        if register in self._exact:
            self._lines.append(f"{target} = p{register}")
            return target, target
        self._lines.append(f"l{target}, h{target} = l{register}, h{register}")
        return f"l{target}", f"h{target}"

    def _output_expression(self, output_index: int, elements: dict[int, tuple[str, str]]) -> str:
        """The pair (lo, hi) of one output's dense entries, each stacked column-major along a new leading dimension."""
        size = self._function.numel_out(output_index)
        if size == 0:
            empty = f"{self._constant_tensor(0.0)}.new_zeros((0, *_batch_shape))"
            return f"({empty}, {empty})"
        entries = [elements.get(p) or (self._constant_tensor(0.0),) * 2 for p in range(size)]
        stacks = ["torch.stack((" + "".join(f"{e[j]}.expand(_batch_shape), " for e in entries) + "))" for j in (0, 1)]
        return f"({stacks[0]}, {stacks[1]})"

    def _assemble(self, returns: list[str]) -> Program:
        f = self._function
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
        return Program("\n".join(lines) + "\n", tuple(self._constants))


def load_program(program: Program, entry: str, filename: str, rules: frozenset[str] | set[str] = frozenset()):
    """The function ``entry`` of a generated ``program``, compiled under ``filename`` (kept in ``linecache`` so
    that tracebacks show the generated lines), with torch, C ``remainder``, CasADi's ``erfinv`` and the interval
    rules ``_rule_OP_*`` of ``rules`` in its namespace."""
    linecache.cache[filename] = (len(program.source), None, program.source.splitlines(True), filename)
    namespace: dict[str, Any] = {"torch": torch, "_remainder": c_remainder, "_erfinv": CasadiErfinv.apply}
    for name in rules:
        namespace[f"_rule_{name}"] = interval_rule(name, erfinv=CasadiErfinv.apply)
    exec(builtins.compile(program.source, filename, "exec"), namespace)
    return namespace[entry]
