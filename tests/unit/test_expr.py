"""The safe expression parser: values, broadcasting, and every rejected construct by message."""

from __future__ import annotations

import ast
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import tvf_mesh.model.expr as expr_mod
from tvf_mesh.errors import ExpressionError, TopologyError
from tvf_mesh.model.expr import MAX_NODES, MAX_SOURCE_CHARS, compile_expr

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
        ("__import__('os')", "expected a math function (no Python builtins), got dunder name '__import__'"),
        ("t.__class__", "got attribute access at column 1"),
        ("(lambda: 1)()", "expected a call of a function name, got a call of a lambda at column 1"),
        ("[1][0]", "got subscript at column 1"),
        ("open('x')", "expected one of the functions abs, acos"),
        ("foo(t)", "got unknown function 'foo'"),
        ("t + bar", "expected one of the names e, pi, r, t, w, got unknown name 'bar' at column 5"),
        ("'abc'", "expected a real number, got string literal 'abc'"),
        ("1j * t", "expected a real number, got complex literal 1j"),
        ("True + t", "expected a real number, got bool literal True"),
        ("(y := 2)", "got assignment expression (walrus) at column 2"),
        ("[t for t in (1, 2)]", "got list comprehension at"),
        ("sin(x=1)", "expected positional arguments in sin(...), got keyword arguments"),
        ("sin(t, t)", "expected 1 argument for function 'sin', got 2"),
        ("atan2(t)", "expected 2 arguments for function 'atan2', got 1"),
        ("sin(*t)", "expected plain arguments in sin(...), got a starred argument"),
        ("t if t else 1", "got conditional expression (use where(cond, a, b)) at"),
        ("t and 1", "got boolean operator (and/or) at"),
        ("sin", "expected a number or a variable, got function 'sin' used as a value"),
        ("t // 2", "expected an operator among + - * / ** %, got operator FloorDiv"),
        ("t @ t", "got operator MatMult"),
        ("~t", "expected unary + or -, got unary operator Invert"),
        ("not t", "got unary operator Not"),
        ("t in (1, 2)", "expected a comparison among < <= > >= == !=, got comparison In"),
        ("t is 1", "got comparison Is"),
        ("(1, 2)", "got tuple at"),
        ("{'a': 1}", "got dict at"),
        ("f'{t}'", "got f-string at"),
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
    msg = "got attribute access at column 8 of 'sin(t)+t.real'"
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
    with pytest.raises(ExpressionError, match=r"expected values for \['phi'\] \(used by 't \+ phi'\), got only \['t'\]"):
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


# Found by tests/unit/test_fuzz_topology.py.


def test_integer_literal_beyond_float64_is_an_expression_error() -> None:
    # float(10**400) raised OverflowError out of the loader
    with pytest.raises(ExpressionError) as info:
        compile_expr("1" + "0" * 400, [], WHERE)
    assert str(info.value).startswith(
        f"{WHERE}: expected a number below 1.8e308 in magnitude, got an integer literal of 401 digits at column 1"
    )


def test_syntax_warning_is_a_syntax_error_not_a_line_on_stderr() -> None:
    # "3not t" made ast.parse print "SyntaxWarning: invalid decimal literal" (an error only under -W error)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(ExpressionError, match=r"got a syntax error \(invalid decimal literal\) at column 1"):
            compile_expr("3not t", [], WHERE)
    assert seen == []


@pytest.mark.parametrize("src", ["__import__('os')", "t.real", "foo", "sin", "t // 2", "not t", "t in (1,)",
                                 "(lambda: 1)()", "sin(x=t)", "sin(*t)", "open(t)", "sin(t, t)", "t if t else 1"])
def test_every_rejection_says_expected_and_got(src: str) -> None:
    with pytest.raises(ExpressionError) as info:
        compile_expr(src, [], WHERE)
    assert re.match(rf"{re.escape(WHERE)}: expected .+, got .+ at column \d+ of ", str(info.value)), info.value
