"""The safe expression parser: values, broadcasting, and every rejected construct by message."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

import tvf_mesh.expr as expr_mod
from tvf_mesh.errors import ExpressionError, TopologyError
from tvf_mesh.expr import MAX_NODES, MAX_SOURCE_CHARS, compile_expr

WHERE = "f.toml: [shape] components[0]"
T = np.linspace(-2.0, 3.0, 11)


def ev(src: str, **values: object) -> np.ndarray:
    e = compile_expr(src, [k for k in values if k != "t"], WHERE, {"r": 2.0, "w": 0.5})
    return e(**values)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("src", "expected"),
    [
        ("1 + 2 * 3", 7.0),
        ("2 ** 3 ** 2", 512.0),
        ("-2 ** 2", -4.0),
        ("7 % 3", 1.0),
        ("7 / 2", 3.5),
        ("+3 - -1", 4.0),
        ("r * w", 1.0),
        ("pi", np.pi),
        ("e", np.e),
        ("atan2(1, 1)", np.pi / 4),
        ("min(2, 3) + max(2, 3)", 5.0),
        ("clip(5, 0, 1) + clip(-5, 0, 1)", 1.0),
        ("asin(1) - arcsin(1)", 0.0),
        ("acos(0) + atan(1) + arccos(1) + arctan(0)", np.pi / 2 + np.pi / 4),
        ("log10(1000) + log(e) + sqrt(16) + abs(-2)", 3.0 + 1.0 + 4.0 + 2.0),
        ("sign(-3) + floor(2.7) + ceil(2.1)", -1.0 + 2.0 + 3.0),
        ("tanh(0) + sinh(0) + cosh(0) + tan(0) + exp(0)", 2.0),
        ("(1 < 2) + (2 <= 2) + (3 > 4) + (3 >= 4) + (1 == 1) + (1 != 1)", 3.0),
        ("0 < 1 < 2", 1.0),
        ("0 < 3 < 2", 0.0),
        ("where(1 > 0, 10, 20)", 10.0),
    ],
)
def test_values(src: str, expected: float) -> None:
    out = ev(src, t=np.zeros(3))
    assert out.shape == (3,)
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-15)


def test_vectorised_functions_match_numpy() -> None:
    np.testing.assert_allclose(
        ev("-r*cos(w*t) + r*sin(w*t)", t=T), -2 * np.cos(0.5 * T) + 2 * np.sin(0.5 * T)
    )
    np.testing.assert_array_equal(ev("where(t < 0, -1, t**2)", t=T), np.where(T < 0, -1.0, T**2))
    np.testing.assert_allclose(ev("exp(-2*t) + abs(sin(t/2))", t=T), np.exp(-2 * T) + np.abs(np.sin(T / 2)))


def test_constant_broadcasts_to_t_and_variables_broadcast() -> None:
    assert ev("3", t=T).shape == T.shape
    out = ev("t + phi", t=T[:, None], phi=np.arange(4.0)[None, :])
    assert out.shape == (11, 4)
    np.testing.assert_allclose(out[:, 2], T + 2.0)
    assert out.dtype == np.float64


def test_integer_literals_are_floats() -> None:
    # int ** negative int would raise in integer numpy; float semantics give 0.25
    np.testing.assert_allclose(ev("2 ** -2", t=np.zeros(1)), 0.25)


def test_floating_errors_do_not_warn() -> None:
    # warnings are errors in this suite: a division by zero must give inf quietly (the loader reports it)
    out = ev("1 / t", t=np.array([0.0, 1.0]))
    assert np.isinf(out[0]) and out[1] == 1.0
    assert np.isnan(ev("log(t)", t=np.array([-1.0]))[0])


@pytest.mark.parametrize(
    ("src", "message"),
    [
        ("__import__('os')", "dunder name '__import__' is not allowed"),
        ("t.__class__", "attribute access is not allowed at column 1"),
        ("(lambda: 1)()", "calls are allowed only on function names, got a call of a lambda at column 1"),
        ("[1][0]", "subscript is not allowed at column 1"),
        ("open('x')", "unknown function 'open' (allowed: abs, acos"),
        ("foo(t)", "unknown function 'foo'"),
        ("t + bar", "unknown name 'bar' (allowed: e, pi, r, t, w) at column 5"),
        ("'abc'", "expected a real number, got string literal 'abc'"),
        ("1j * t", "expected a real number, got complex literal 1j"),
        ("True + t", "expected a real number, got bool literal True"),
        ("(y := 2)", "assignment expression (walrus) is not allowed at column 2"),
        ("[t for t in (1, 2)]", "list comprehension is not allowed"),
        ("sin(x=1)", "keyword arguments are not allowed in sin(...)"),
        ("sin(t, t)", "function 'sin' expected 1 argument, got 2"),
        ("atan2(t)", "function 'atan2' expected 2 arguments, got 1"),
        ("sin(*t)", "starred argument is not allowed in sin(...)"),
        ("t if t else 1", "conditional expression (use where(cond, a, b)) is not allowed"),
        ("t and 1", "boolean operator (and/or) is not allowed"),
        ("sin", "function 'sin' used as a value"),
        ("t // 2", "operator FloorDiv is not allowed"),
        ("t @ t", "operator MatMult is not allowed"),
        ("~t", "unary operator Invert is not allowed"),
        ("not t", "unary operator Not is not allowed"),
        ("t in (1, 2)", "comparison In is not allowed"),
        ("t is 1", "comparison Is is not allowed"),
        ("(1, 2)", "tuple is not allowed"),
        ("{'a': 1}", "dict is not allowed"),
        ("f'{t}'", "f-string is not allowed"),
        ("1 +", "expected an expression, got a syntax error"),
        ("import os", "expected an expression, got a syntax error"),
        ("", "expected an expression, got an empty string"),
    ],
)
def test_rejected(src: str, message: str) -> None:
    with pytest.raises(ExpressionError) as info:
        compile_expr(src, [], WHERE, {"r": 2.0, "w": 0.5})
    text = str(info.value)
    assert text.startswith(WHERE + ": ")
    assert message in text


def test_position_is_reported() -> None:
    msg = "attribute access is not allowed at column 8 of 'sin(t)+t.real'"
    with pytest.raises(ExpressionError, match=re.escape(msg)):
        compile_expr("sin(t)+t.real", [], WHERE)


def test_expression_error_is_a_topology_error() -> None:
    assert issubclass(ExpressionError, TopologyError)


def test_length_and_node_limits() -> None:
    with pytest.raises(ExpressionError, match=f"expected at most {MAX_SOURCE_CHARS} characters, got 1001"):
        compile_expr("1" * 1001, [], WHERE)
    src = "+".join(["t"] * 300)  # 600 chars, but > 500 nodes
    assert len(src) <= MAX_SOURCE_CHARS
    with pytest.raises(ExpressionError, match=f"expected at most {MAX_NODES} syntax nodes"):
        compile_expr(src, [], WHERE)
    deep = "(" * 300 + "t" + ")" * 300
    with pytest.raises(ExpressionError, match="expected an expression"):
        compile_expr(deep, [], WHERE)


def test_call_checks_variables() -> None:
    e = compile_expr("t + phi", ["phi"], WHERE)
    with pytest.raises(ExpressionError, match=r"needs \['phi'\]"):
        e(t=np.zeros(2))
    with pytest.raises(ExpressionError, match=r"got unknown \['k'\]"):
        e(t=np.zeros(2), phi=1.0, k=2.0)
    assert e.names == frozenset({"t", "phi"})


def test_names_may_not_clash() -> None:
    with pytest.raises(ExpressionError, match="expected distinct variable, constant and function names"):
        compile_expr("t", ["sin"], WHERE)
    with pytest.raises(ExpressionError, match="expected distinct variable, constant and function names"):
        compile_expr("t", ["phi"], WHERE, {"phi": 1.0})


def test_module_never_calls_eval_exec_or_compile() -> None:
    tree = ast.parse(Path(expr_mod.__file__).read_text())
    called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert not called & {"eval", "exec", "compile", "__import__"}
