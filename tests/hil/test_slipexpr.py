"""Issue 11, finding 1: a slip expression from a config, a --set or a log never runs code.

The expressions are parsed by a whitelisted grammar (tmrctl.hil.slipexpr) and checked over
the run's time grid before anything runs. Each payload of the finding is fed through the
entry points that read one (sim --set, sim/hil/demo --config, replay --resim of a log) and
must be refused with exit 2 while the file it would create stays absent.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tmrctl.firmware import config
from tmrctl.hil import sim
from tmrctl.hil.slipexpr import MAX_CHARS, SlipExpressionError, compile_slip, slip_function


def payloads(target: Path) -> list[str]:
    """Expressions that would create ``target`` if they were ever run."""
    t = str(target)
    return [
        # the finding's subclasses walk from an empty __builtins__ to os.system
        "(lambda: [c for c in ().__class__.__base__.__subclasses__() if c.__name__ == "
        f"'_wrap_close'][0].__init__.__globals__['system']('touch {t}'))()",
        f"[c for c in ().__class__.__bases__[0].__subclasses__() if 'wrap' in c.__name__][0]"
        f".__init__.__globals__['popen']('touch {t}')",
        f"__import__('os').system('touch {t}')",
        f"open('{t}', 'w')",
        f"exec(\"open('{t}','w')\")",
        f"(t).__class__.__mro__[1].__subclasses__() and open('{t}','w')",
        f"0.1 if open('{t}','w') else 0.2",
        f"[open('{t}','w') for t in (1,)]",
        f"{{open('{t}','w')}}",
        f"cos.__self__.__loader__.load_module('os').system('touch {t}')",
        f"sin(t, key=open('{t}','w'))",
        f"sin(*[open('{t}','w')])",
        f"(x := open('{t}','w'))",
    ]


def test_no_payload_runs_or_passes(tmp_path):
    target = tmp_path / "pwned"
    for expr in payloads(target):
        with pytest.raises(SlipExpressionError):
            slip_function(expr)
    assert not target.exists()


def tmrctl(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *args],
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def assert_refused(p: subprocess.CompletedProcess[str], needle: str) -> None:
    text = p.stderr + p.stdout
    assert "Traceback" not in text, text
    assert p.returncode == 2, text
    assert any(needle in ln and "error" in ln for ln in text.splitlines()), text


def _toml(expr: str) -> str:
    return f"[sim]\nplant = \"prescribed\"\nslip_left = {json.dumps(expr)}\n"


def test_sim_hil_demo_refuse_the_payload_from_set_and_config(tmp_path):
    target = tmp_path / "pwned"
    expr = payloads(target)[0]
    cfg = tmp_path / "evil.toml"
    cfg.write_text(_toml(expr))
    runs = [
        ("sim", "--set", "sim.plant=prescribed", "--set", f"sim.slip_left={json.dumps(expr)}",
         "--out", str(tmp_path / "s")),
        ("sim", "--config", str(cfg), "--out", str(tmp_path / "s")),
        ("hil", "--config", str(cfg), "--workdir", str(tmp_path / "h"), "--duration", "2"),
        ("demo", "--config", str(cfg), "--out", str(tmp_path / "d")),
    ]
    for args in runs:
        p = tmrctl(*args)
        assert_refused(p, "sim.slip_left")
        assert not target.exists(), args
    assert not (tmp_path / "s" / "metrics.json").exists()


@pytest.fixture(scope="module")
def evil_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A sim log whose recorded config carries the payload in sim.slip_left."""
    from tmrctl.host.log import sim_log as simlog

    d = tmp_path_factory.mktemp("evil")
    target = d / "pwned"
    cfg = config.load(overrides=["sim.plant=prescribed", "sim.duration=1"])
    res = sim.run(sim.build(cfg))
    # past validation, as a hostile log would hold it
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, slip_left=payloads(target)[0]))
    log = simlog.write(d / "run.mcap", res.signals, cfg, res.info, {})
    return log, target


def test_replay_resim_refuses_a_log_carrying_the_payload(evil_log):
    log, target = evil_log
    p = tmrctl("replay", str(log), "--resim", "--quiet")
    assert_refused(p, "sim.slip_left")
    assert not target.exists()


def test_replay_resim_refuses_a_log_whose_slip_fails_in_the_run(tmp_path, evil_log):
    log, _ = evil_log
    p = tmrctl("replay", str(log), "--resim", "--quiet", "--set",
               'sim.slip_left="0.1*sqrt(0.5-t)"')
    assert_refused(p, "t=0.5001")


def test_power_tower_is_refused_at_once():
    # 9**9**9 as integers runs for more than 20 minutes; here it is a float overflow
    p = tmrctl("sim", "--plant", "prescribed", "--set", 'sim.slip_left="9**9**9"',
               "--no-figures", "--no-log", timeout=60)
    assert_refused(p, "overflow")
    for expr in ("9**9**9", "(9**9)**(9**9)", "0.1*sin(t) + 0*exp(t*1e3)",
                 "0.1 + 0*2**(t*1e6)", "exp(exp(exp(t+10)))"):
        with pytest.raises(SlipExpressionError, match="overflow|not a finite"):
            slip_function(expr, 1.0)
    # an overflow inside that the expression maps back to a finite value is valid, and
    # the step-by-step value is the one checked (IEEE, as numpy's), never an exception
    f = slip_function("1/(1+2**(t*1e6)) - 0.5", 1.0)
    assert f(0.5) == -0.5 and f(-1e-4) == pytest.approx(0.5)


def test_domain_error_during_the_run_is_refused_before_it(tmp_path):
    out = tmp_path / "o"
    p = tmrctl("sim", "--plant", "prescribed", "--set", 'sim.slip_left="0.1*sqrt(2.2-t)"',
               "--duration", "5", "--out", str(out))
    assert_refused(p, "t=2.2001")
    assert not out.exists()  # refused before the run made its output
    # with a run shorter than 2.2 s it is valid: the grid is the run's
    sc = sim.build(config.load(overrides=["sim.plant=prescribed", "sim.duration=2",
                                          'sim.slip_left="0.1*sqrt(2.2-t)"']))
    assert sc.plant.fl(1.0) == pytest.approx(0.1 * math.sqrt(1.2))


@pytest.mark.parametrize("expr, needle", [
    ("x" * (MAX_CHARS + 1), "characters long"),
    ("+".join(["t"] * 100), "terms"),
    ("t.real", "Attribute"),
    ("'0.1'", "constant"),
    ("True", "constant"),
    ("1j", "constant"),
    ("t % 2", "operator %"),
    ("t // 2", "operator //"),
    ("t ^ 2", "operator \\^"),
    ("t if t else 0", "IfExp"),
    ("t < 1", "Compare"),
    ("sin(t, t)", "takes 1 argument"),
    ("sin", "unknown name"),  # a bare function name is not a value
    ("1e999*t", "number this large"),
    ("1/0 + t", "constant part 1/0 is inf"),
    ("sqrt(-1) + t", "constant part sqrt.* is nan"),
])
def test_grammar_refusals_name_the_problem(expr, needle):
    with pytest.raises(SlipExpressionError, match=needle):
        compile_slip(expr)


# --------------------------------------------------------------------- property-based
# A strategy that builds an expression string and, alongside, its value as a function of
# t computed by a direct reference (never by evaluating the string).
_FUN1 = {"sin": math.sin, "cos": math.cos, "tanh": math.tanh, "atan": math.atan,
         "exp": math.exp, "sqrt": math.sqrt, "log": math.log, "abs": math.fabs}


def _leaf() -> st.SearchStrategy[tuple[str, object]]:
    num = st.floats(-10, 10, allow_nan=False).map(lambda v: (repr(v), lambda t, v=v: v))
    return st.one_of(st.just(("t", lambda t: t)), st.just(("pi", lambda t: math.pi)), num)


def _extend(kids: st.SearchStrategy) -> st.SearchStrategy:
    def binop(a, op, b):
        (sa, fa), (sb, fb) = a, b
        ops = {"+": lambda t: fa(t) + fb(t), "-": lambda t: fa(t) - fb(t),
               "*": lambda t: fa(t) * fb(t), "/": lambda t: fa(t) / fb(t),
               "**": lambda t: math.pow(fa(t), fb(t))}
        return f"({sa}){op}({sb})", ops[op]

    def call(name, a):
        sa, fa = a
        return f"{name}({sa})", lambda t: _FUN1[name](fa(t))

    return st.one_of(
        st.builds(binop, kids, st.sampled_from(["+", "-", "*", "/", "**"]), kids),
        st.builds(call, st.sampled_from(sorted(_FUN1)), kids),
        kids.map(lambda a: (f"-({a[0]})", lambda t, f=a[1]: -f(t))),
    )


EXPRS = st.recursive(_leaf(), _extend, max_leaves=6)
SLOW = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SLOW
@given(EXPRS, st.floats(-5, 5, allow_nan=False))
def test_evaluator_agrees_with_a_direct_reference(e, t):
    text, ref = e
    try:
        want = ref(t)
        ok = math.isfinite(want)
    except (ValueError, ZeroDivisionError, OverflowError):
        ok = False
    try:
        _, f = compile_slip(text)
    except SlipExpressionError:
        return  # refused: a constant part failed, or the text is too long
    got = f(t)  # never raises: IEEE inf/nan where math would
    if ok:
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


@SLOW
@given(EXPRS)
def test_a_checked_expression_is_finite_and_bounded_on_its_grid(e):
    text, _ = e
    try:
        f = slip_function(text, t_end=0.5, dt=0.01)
    except SlipExpressionError as err:
        assert "\n" not in str(err)
        return
    for k in range(51):
        for t in (k * 0.01 - 1e-4, k * 0.01, k * 0.01 + 1e-4):
            v = f(t)
            assert math.isfinite(v) and -1.0 < v < 1.0


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=120) | st.text(alphabet="t0123456789.+-*/()e ,sincoqrtlgpx_[]'",
                                       max_size=80))
def test_any_text_is_refused_or_compiled_never_crashes(text):
    try:
        compile_slip(text)
    except SlipExpressionError as err:
        assert "\n" not in str(err).replace(repr(text), "")
