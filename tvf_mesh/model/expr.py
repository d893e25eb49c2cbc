"""Safe, vectorised expressions of time for shapes and leader inputs.

Topology files describe h(t) and u0(t) as strings such as ``"-r*cos(w*t+phi)"``. They come from
files that may travel between hosts, so they are never handed to ``eval``/``exec``/``compile``:
the string is parsed with ``ast.parse(mode="eval")``, every node is checked against a whitelist and
turned into a tree of closures over numpy float64 arrays.

Grammar (everything else is rejected with an ExpressionError "<where>: expected X, got <the construct>
at column C of '<source>'"):

* literals: int and float numbers (evaluated as float); names ``t``, ``pi``, ``e`` and the variable /
  constant names the caller allows;
* operators: binary ``+ - * / ** %``, unary ``+ -``, comparisons ``< <= > >= == !=`` (1.0 for true,
  0.0 for false; chains like ``0 < t < 1`` are supported);
* functions: sin cos tan exp log log10 sqrt abs tanh sinh cosh arcsin arccos arctan (also asin acos
  atan), atan2(y, x), sign floor ceil, min(a, b) and max(a, b) (elementwise), clip(x, lo, hi) and
  where(cond, a, b) (cond non-zero selects a).

Limits: at most 1000 characters and 500 AST nodes. Evaluation silences numpy floating-point warnings;
callers check results for non-finite values (the topology loader does so on a grid at load time).
"""

from __future__ import annotations

import ast
import warnings
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tvf_mesh.errors import ExpressionError

FloatArray = NDArray[np.float64]
_Fn = Callable[[Mapping[str, FloatArray]], FloatArray]

MAX_SOURCE_CHARS = 1000
MAX_NODES = 500

BUILTIN_CONSTANTS: dict[str, float] = {"pi": float(np.pi), "e": float(np.e)}

_UNARY_FUNCS: dict[str, Callable[[FloatArray], FloatArray]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "exp": np.exp,
    "log": np.log,
    "log10": np.log10,
    "sqrt": np.sqrt,
    "abs": np.abs,
    "tanh": np.tanh,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "arcsin": np.arcsin,
    "arccos": np.arccos,
    "arctan": np.arctan,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "sign": np.sign,
    "floor": np.floor,
    "ceil": np.ceil,
}
_BINARY_FUNCS: dict[str, Callable[[FloatArray, FloatArray], FloatArray]] = {
    "atan2": np.arctan2,
    "min": np.minimum,
    "max": np.maximum,
}
_TERNARY_FUNCS: dict[str, Callable[[FloatArray, FloatArray, FloatArray], FloatArray]] = {
    # clip as min(max(x, lo), hi): np.clip rejects array bounds with lo > hi in some versions
    "clip": lambda x, lo, hi: np.minimum(np.maximum(x, lo), hi),
    "where": lambda c, a, b: np.where(c != 0.0, a, b),
}
FUNCTIONS: tuple[str, ...] = tuple(sorted({*_UNARY_FUNCS, *_BINARY_FUNCS, *_TERNARY_FUNCS}))

_BINOPS: dict[type[ast.operator], Callable[[FloatArray, FloatArray], FloatArray]] = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
    ast.Mod: np.mod,
}
_CMPOPS: dict[type[ast.cmpop], Callable[[FloatArray, FloatArray], NDArray[np.bool_]]] = {
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
    ast.Eq: np.equal,
    ast.NotEq: np.not_equal,
}

# Friendly names for the constructs people most often try.
_CONSTRUCT_NAMES: dict[type[ast.AST], str] = {
    ast.Attribute: "attribute access",
    ast.Subscript: "subscript",
    ast.Lambda: "lambda",
    ast.ListComp: "list comprehension",
    ast.SetComp: "set comprehension",
    ast.DictComp: "dict comprehension",
    ast.GeneratorExp: "generator expression",
    ast.NamedExpr: "assignment expression (walrus)",
    ast.IfExp: "conditional expression (use where(cond, a, b))",
    ast.BoolOp: "boolean operator (and/or)",
    ast.List: "list",
    ast.Tuple: "tuple",
    ast.Set: "set",
    ast.Dict: "dict",
    ast.JoinedStr: "f-string",
    ast.Starred: "starred argument",
    ast.Await: "await",
    ast.Yield: "yield",
    ast.YieldFrom: "yield",
    ast.Slice: "slice",
}


def _const(value: float) -> _Fn:
    arr = np.asarray(value, dtype=np.float64)
    return lambda env: arr


class Expr:
    """A compiled expression; call it with arrays (or floats) for its variables."""

    def __init__(self, src: str, where: str, variables: tuple[str, ...], names: frozenset[str], fn: _Fn):
        self.src = src
        self.where = where
        self.variables = variables  # names the caller may (must, if used) pass
        self.names = names  # variables the expression actually uses
        self._fn = fn

    def __repr__(self) -> str:
        return f"Expr({self.src!r})"

    def __call__(self, **values: FloatArray | float) -> FloatArray:
        unknown = sorted(set(values) - set(self.variables))
        if unknown:
            raise ExpressionError(
                f"{self.where}: expected values for {list(self.variables)}, got unknown {unknown}"
            )
        missing = sorted(self.names - set(values))
        if missing:
            raise ExpressionError(
                f"{self.where}: expected values for {missing} (used by {self.src!r}), got only {sorted(values)}"
            )
        env = {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}
        shape = np.broadcast_shapes(*(a.shape for a in env.values())) if env else ()
        with np.errstate(all="ignore"):
            out = self._fn(env)
        # Constant (or t-free) expressions still have one value per sample of the inputs.
        return np.array(np.broadcast_to(out, np.broadcast_shapes(out.shape, shape)), dtype=np.float64)


def _position(node: ast.AST, src: str) -> str:
    line = getattr(node, "lineno", 1)
    col = getattr(node, "col_offset", 0)
    pos = f"column {col + 1}" if line == 1 else f"line {line} column {col + 1}"
    return f"{pos} of {src!r}"


class _Builder:
    def __init__(self, src: str, where: str, variables: tuple[str, ...], constants: Mapping[str, float]):
        self.src = src
        self.where = where
        self.variables = variables
        self.constants = constants
        self.used: set[str] = set()

    def fail(self, node: ast.AST, expected: str, got: str) -> ExpressionError:
        return ExpressionError(f"{self.where}: expected {expected}, got {got} at {_position(node, self.src)}")

    def allowed_names(self) -> str:
        return ", ".join(sorted({*self.variables, *self.constants, *BUILTIN_CONSTANTS}))

    def build(self, node: ast.AST) -> _Fn:
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, int | float):
                kind = "string" if isinstance(v, str | bytes) else type(v).__name__
                raise self.fail(node, "a real number", f"{kind} literal {v!r}")
            try:
                return _const(float(v))
            except OverflowError:  # an int literal beyond float64
                raise self.fail(
                    node, "a number below 1.8e308 in magnitude", f"an integer literal of {len(str(v))} digits"
                ) from None
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            operand = self.build(node.operand)
            if isinstance(node.op, ast.USub):
                return lambda env: np.negative(operand(env))
            if isinstance(node.op, ast.UAdd):
                return operand
            raise self.fail(node, "unary + or -", f"unary operator {type(node.op).__name__}")
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                raise self.fail(node, "an operator among + - * / ** %", f"operator {type(node.op).__name__}")
            left, right = self.build(node.left), self.build(node.right)
            return lambda env: op(left(env), right(env))
        if isinstance(node, ast.Compare):
            return self.compare(node)
        if isinstance(node, ast.Call):
            return self.call(node)
        what = _CONSTRUCT_NAMES.get(type(node), type(node).__name__)
        raise self.fail(node, "numbers, names, operators, comparisons and function calls", what)

    def name(self, node: ast.Name) -> _Fn:
        nm = node.id
        if nm.startswith("__"):
            raise self.fail(node, "a math name (no Python builtins)", f"dunder name {nm!r}")
        if nm in self.variables:
            self.used.add(nm)
            return lambda env: env[nm]
        if nm in self.constants:
            return _const(self.constants[nm])
        if nm in BUILTIN_CONSTANTS:
            return _const(BUILTIN_CONSTANTS[nm])
        if nm in FUNCTIONS:
            raise self.fail(node, "a number or a variable", f"function {nm!r} used as a value (call it: {nm}(...))")
        raise self.fail(node, f"one of the names {self.allowed_names()}", f"unknown name {nm!r}")

    def compare(self, node: ast.Compare) -> _Fn:
        ops = []
        for op in node.ops:
            f = _CMPOPS.get(type(op))
            if f is None:
                raise self.fail(node, "a comparison among < <= > >= == !=", f"comparison {type(op).__name__}")
            ops.append(f)
        operands = [self.build(node.left), *(self.build(c) for c in node.comparators)]

        def fn(env: Mapping[str, FloatArray]) -> FloatArray:
            vals = [o(env) for o in operands]
            acc: NDArray[np.bool_] = np.asarray(True)
            for k, f in enumerate(ops):
                acc = np.logical_and(acc, f(vals[k], vals[k + 1]))
            return acc.astype(np.float64)

        return fn

    def call(self, node: ast.Call) -> _Fn:
        if not isinstance(node.func, ast.Name):
            what = _CONSTRUCT_NAMES.get(type(node.func), type(node.func).__name__)
            raise self.fail(node, "a call of a function name", f"a call of a {what}")
        fname = node.func.id
        if fname.startswith("__"):
            raise self.fail(node, "a math function (no Python builtins)", f"dunder name {fname!r}")
        if node.keywords:
            raise self.fail(node, f"positional arguments in {fname}(...)", "keyword arguments")
        arity = 1 if fname in _UNARY_FUNCS else 2 if fname in _BINARY_FUNCS else 3
        if fname not in FUNCTIONS:
            raise self.fail(node, f"one of the functions {', '.join(FUNCTIONS)}", f"unknown function {fname!r}")
        for a in node.args:
            if isinstance(a, ast.Starred):
                raise self.fail(a, f"plain arguments in {fname}(...)", "a starred argument")
        if len(node.args) != arity:
            plural = "argument" if arity == 1 else "arguments"
            raise self.fail(node, f"{arity} {plural} for function {fname!r}", f"{len(node.args)}")
        args = [self.build(a) for a in node.args]
        if fname in _UNARY_FUNCS:
            f1 = _UNARY_FUNCS[fname]
            (a0,) = args
            return lambda env: f1(a0(env))
        if fname in _BINARY_FUNCS:
            f2 = _BINARY_FUNCS[fname]
            a0, a1 = args
            return lambda env: f2(a0(env), a1(env))
        f3 = _TERNARY_FUNCS[fname]
        a0, a1, a2 = args
        return lambda env: f3(a0(env), a1(env), a2(env))


def compile_expr(
    src: str,
    variables: Sequence[str],
    where: str,
    constants: Mapping[str, float] | None = None,
) -> Expr:
    """Compile `src` into an Expr of `variables` (``t`` is always one); `constants` are fixed names.

    `where` locates the expression for messages, e.g. ``"example1.toml: [leader_input] u0[2]"``.
    """
    if not isinstance(src, str):
        raise ExpressionError(f"{where}: expected an expression string, got {type(src).__name__} {src!r}")
    if len(src) > MAX_SOURCE_CHARS:
        raise ExpressionError(f"{where}: expected at most {MAX_SOURCE_CHARS} characters, got {len(src)}")
    if not src.strip():
        raise ExpressionError(f"{where}: expected an expression, got an empty string")
    consts = dict(constants or {})
    var_t = tuple(dict.fromkeys(["t", *variables]))
    clash = sorted(set(var_t) & (set(consts) | set(FUNCTIONS)))
    if clash:
        raise ExpressionError(
            f"{where}: expected distinct variable, constant and function names, got {clash}"
        )
    bad = sorted(set(consts) & set(FUNCTIONS))
    if bad:
        raise ExpressionError(f"{where}: expected constant names that are not functions, got {bad}")
    try:
        # A SyntaxWarning ("invalid decimal literal" in "3not t") is a syntax error here, as it is under
        # warnings-as-errors, instead of a line on stderr.
        with warnings.catch_warnings():
            warnings.simplefilter("error", SyntaxWarning)
            tree = ast.parse(src.strip(), mode="eval")
    except SyntaxError as exc:
        col = (exc.offset or 1) if exc.lineno in (None, 1) else exc.offset
        raise ExpressionError(
            f"{where}: expected an expression, got a syntax error ({exc.msg}) at column {col} of {src!r}"
        ) from None
    except (RecursionError, MemoryError, ValueError) as exc:
        raise ExpressionError(f"{where}: expected an expression, got unparsable input ({exc})") from None
    n_nodes = sum(1 for _ in ast.walk(tree))
    if n_nodes > MAX_NODES:
        raise ExpressionError(f"{where}: expected at most {MAX_NODES} syntax nodes, got {n_nodes} in {src!r}")
    builder = _Builder(src.strip(), where, var_t, consts)
    fn = builder.build(tree.body)
    return Expr(src, where, var_t, frozenset(builder.used), fn)
