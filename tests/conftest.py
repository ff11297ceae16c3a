"""Fixtures shared by the test modules, and the XLA setting of the suite.

The suite is bound by building programs, not by running them: most tests trace, lower and compile a
program (a vmapped env step, a task flight, a training chunk) and run it briefly (JAX's tracing, its
lowering and XLA's compile took 272 s, 152 s and 597 s of the suite's 1324 test-seconds:
docs/performance.md, "Test suite"). XLA's CPU backend at optimisation
level 0 compiles those programs in about half the time, so the suite runs with it unless the
caller's XLA_FLAGS choose a level (subprocesses inherit it). The HLO, and so the operations and
their order, are the same; only LLVM's code generation is cheaper. One program gives the same
bits run after run, but two different programs of the same arithmetic (the gym env's packed step
and `BlimpEnv.step`) can differ in the last float32 bit at level 0, where at the default level
they agree exactly (tests/integrations/test_gym.py). Timings belong in `python -m eval.bench`, which runs at
XLA's default level.

The suite also compiles with XLA's legacy CPU emitters (`xla_cpu_use_fusion_emitters=false`, added to
every compilation by `_codegen_switch` below), which compile the suite's programs in about half the
time of the fusion emitters: XLA's backend compile took 1119 s of the suite's 1978 test-seconds with
them (docs/performance.md, "Test suite"). They fuse differently, so two programs of the same
arithmetic can differ in the last float32 bit where the fusion emitters agree; the tests that
compare two programs bit for bit carry `@pytest.mark.exact_codegen` and compile with XLA's own
emitters. A caller's XLA_FLAGS that name `xla_cpu_use_fusion_emitters` turn the switch off.
"""

import collections
import os
import shutil
import tempfile

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

# One persistent compilation cache for the whole run, made here by the first process (pytest's, or
# xdist's controller) and inherited by its workers and by every subprocess a test starts: a program
# that two modules, two workers or a test's subprocess build alike is compiled once. A caller's
# JAX_COMPILATION_CACHE_DIR is used as it is and kept; the run's own is removed at its end.
_CACHE_OWNED = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _CACHE_OWNED:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="blimpjax-tests-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import jax  # noqa: E402
import pytest  # noqa: E402

from eval.bench.startup import STAGES  # noqa: E402

_LEGACY_EMITTERS = {"xla_cpu_use_fusion_emitters": False}
_codegen = {"legacy": False}


def _codegen_switch() -> bool:
    """Add the legacy emitters to every compilation's options while `_codegen["legacy"]` holds, as
    `jax.jit(..., compiler_options=...)` would for one function (JAX's private compile-options builder;
    where a JAX version has another one, the suite compiles with XLA's defaults, slower)."""
    try:
        from jax._src import compiler
    except ImportError:
        return False
    build = getattr(compiler, "get_compile_options", None)
    if build is None or "env_options_overrides" not in build.__code__.co_varnames:
        return False

    def get_compile_options(*args, env_options_overrides=None, **kwargs):
        if _codegen["legacy"]:
            env_options_overrides = {**_LEGACY_EMITTERS, **(env_options_overrides or {})}
        return build(*args, env_options_overrides=env_options_overrides, **kwargs)

    compiler.get_compile_options = get_compile_options
    return True


# The switch exists where the caller's XLA_FLAGS leave the emitters to the suite and JAX has the builder.
_SWITCH = "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", "") and _codegen_switch()
_codegen["legacy"] = _SWITCH


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Each test (its fixtures' set-up included) compiles with the emitters it asks for; switching
    clears JAX's caches, so that no program compiled with the other emitters is reused."""
    legacy = _SWITCH and item.get_closest_marker("exact_codegen") is None
    if legacy != _codegen["legacy"]:
        jax.clear_caches()
        _codegen["legacy"] = legacy
    yield


# `pytest --jax-stages`: the seconds JAX spent tracing, lowering and compiling, by test (its own events,
# `jax.monitoring`), summed over the run and printed for the slowest tests at its end.
_spent: collections.Counter = collections.Counter()
_by_test: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


def pytest_addoption(parser):
    parser.addoption(
        "--jax-stages",
        action="store_true",
        help="print the seconds JAX spent tracing, lowering and compiling, in all and for the slowest tests",
    )


def _listen(event, duration, **_):
    if event in STAGES:
        _spent[STAGES[event].removesuffix("_s")] += duration


def pytest_configure(config):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    if config.getoption("--jax-stages"):
        jax.monitoring.register_event_duration_secs_listener(_listen)


def pytest_unconfigure(config):
    if _CACHE_OWNED:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Each phase's report carries what JAX spent in it (to the main process, under xdist)."""
    report = (yield).get_result()
    if item.config.getoption("--jax-stages"):
        report.user_properties.append(("jax_stages", dict(_spent)))
        _spent.clear()


def pytest_runtest_logreport(report):
    for name, value in report.user_properties:
        if name == "jax_stages":
            _by_test[report.nodeid].update(value)
            _by_test[report.nodeid]["test"] += report.duration


def pytest_terminal_summary(terminalreporter, config):
    if not config.getoption("--jax-stages") or not _by_test:
        return
    total = sum(_by_test.values(), collections.Counter())
    write = terminalreporter.write_line
    terminalreporter.section("JAX's tracing, lowering and compiling (s)")
    columns = ("test", "trace", "lower", "compile")
    write(" ".join(f"{c:>8}" for c in columns) + "   (test: set-up, call and teardown)")
    write(" ".join(f"{total[c]:8.1f}" for c in columns) + "   all tests")
    for nodeid, spent in sorted(_by_test.items(), key=lambda kv: -kv[1]["test"])[:25]:
        write(" ".join(f"{spent[c]:8.1f}" for c in columns) + f"   {nodeid}")


# The modules that take longest (compile-bound), first: with `-n 2 --dist loadfile` (pyproject's
# addopts) each module runs whole on one worker, so the longest ones must not start last.
LONGEST_FIRST = (
    "test_trainer.py",
    "test_controllers.py",
    "test_learning.py",
    "test_ppo.py",
    "test_planner.py",
    "test_residual.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))
