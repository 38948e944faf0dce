"""Every option default is declared once: on a settings dataclass field, and nowhere else in ``src/``.

1. Walking every ``hbvpr`` subcommand's parser: an option either comes from a field of the dataclasses the
   parser records (``config_classes``; its argparse default is None, its help shows the field's default, and
   parsing nothing gives the dataclass default) or it has no value default at all (paths, outputs, switches).
2. Reading ``src/hbvpr`` as syntax: no function parameter, keyword argument, module constant or argparse
   ``default=`` writes a field's default literal a second time (``exclude_recent=50``, ``k=5``, ...).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
from pathlib import Path

import pytest

from hbvpr.cli import build_parser
from hbvpr.cli._options import config_from_args

SRC = Path(__file__).resolve().parents[1] / "src" / "hbvpr"

# (module path, setting name, value): the same name and value written on purpose for another setting
ALLOWED = {
    ("bench/config.py", "batches", (1,)): "StudyConfig.benchmark_config: the study times batch 1 by design, "
                                          "whatever BenchmarkConfig's default",
    ("bench/map_search.py", "repeats", 30): "run_map_search's own timed calls per size; StudyConfig.repeats is "
                                            "the study's (a different setting with the same name)",
    ("bench/map_search.py", "model", "HB12-FN"): "run_map_search's model (the benchmark's); MapBuildConfig.model "
                                                 "is the map's (batch's area: not changed here)",
    ("maps/backends/remote_view.py", "k", 5): "RemoteMapView.search_bits mirrors Map.search_bits (batch's area: "
                                              "to take MapQueryConfig.k)",
    ("bench/map_search.py", "threads", 1): "the loop-step timing builds its map single-threaded by design",
    ("bench/map_search.py", "seed", 0): "the seed of the random padding codes, not TrainConfig.seed",
    ("bench/runners/base.py", "seed", 0): "the seed of random benchmark weights, not TrainConfig.seed",
    ("engine/model.py", "threads", 1): "the engine's own default below maps and the CLI (it cannot import their "
                                       "settings): single-threaded unless asked",
    ("formats/loader.py", "threads", 1): "as engine/model.py: the loader's default below maps and the CLI",
    ("vpr/describers/engine.py", "threads", 1): "the describer's default below maps (vpr cannot import maps), "
                                                "and its per-thread replicas run one thread each by design",
}


def _parsers():
    """Yield (command words, parser) for every subcommand, nested ones (``map query``) included."""
    todo = [((), build_parser())]
    while todo:
        words, parser = todo.pop()
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if words:
            yield words, parser
        for sub in subs:
            todo.extend(((*words, name), p) for name, p in sub.choices.items() if p not in
                        [q for _, q in todo])


def _fields(parser) -> dict[str, tuple[type, dataclasses.Field]]:
    """Return field name -> (dataclass, field) of the settings the parser's options were generated from."""
    out = {}
    for cls in parser.get_default("config_classes") or ():
        flags = parser.get_default("config_flags")
        for f in dataclasses.fields(cls):
            if f.name in flags and "help" in f.metadata:
                out.setdefault(f.name, (cls, f))
    return out


def _shown(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)


def _minimal_argv(parser) -> tuple[list[str], set[str]]:
    """Return the shortest command line the parser accepts ("1" for each positional and required option) and
    the dests it sets."""
    argv, dests = [], set()
    for action in parser._actions:
        if not action.option_strings and not isinstance(action, argparse._SubParsersAction) and action.nargs != "*":
            argv.append("1")
        elif action.option_strings and action.required:
            argv += [action.option_strings[0], "1"] if action.nargs != 0 else [action.option_strings[0]]
        else:
            continue
        dests.add(action.dest)
    for group in parser._mutually_exclusive_groups:
        if group.required:
            argv += [group._group_actions[0].option_strings[0], "1"]
            dests.add(group._group_actions[0].dest)
    return argv, dests


PARSERS = list(_parsers())


def test_the_walk_sees_the_commands_this_test_is_about():
    names = {" ".join(words) for words, _ in PARSERS}
    assert {"loop", "map build", "map add", "map query", "map calibrate", "map publish", "bag info", "evaluate",
            "benchmark", "study", "train", "export", "demo"} <= names
    derived = {" ".join(words): {c.__name__ for c in p.get_default("config_classes") or ()} for words, p in PARSERS}
    assert derived["loop"] == {"LoopConfig", "TruthConfig", "SourceOptions"}
    assert derived["map calibrate"] == {"CalibrationConfig", "TruthConfig", "SourceOptions"}
    assert derived["map query"] == {"MapQueryConfig", "TruthConfig", "SourceOptions"}
    assert derived["map build"] == {"MapBuildConfig", "SourceOptions"}


@pytest.mark.parametrize("words,parser", PARSERS, ids=[" ".join(w) for w, _ in PARSERS])
def test_every_option_default_is_a_fields_or_none(words, parser):
    fields = _fields(parser)
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
            continue
        if action.default is argparse.SUPPRESS:  # --debug: absent unless given
            continue
        if action.dest in fields:
            cls, field = fields[action.dest]
            assert action.default is None, (words, action.dest, "a generated option keeps the field's default")
            meta, default = field.metadata, field.default
            if action.help is argparse.SUPPRESS:  # an old spelling (aliases), hidden
                continue
            if meta.get("default_text") is not None:
                assert "(default: " in action.help, (words, action.dest)
            elif default not in (None, False, True, (), "") and not meta.get("negate"):
                assert action.help.endswith(f"(default: {_shown(default)})"), (words, action.dest, action.help)
            continue
        switch = isinstance(action, (argparse._StoreTrueAction, argparse._StoreConstAction)) \
            and action.default in (None, False)
        assert action.default is None or switch, (
            f"hbvpr {' '.join(words)} {action.option_strings or action.dest}: default {action.default!r} written "
            "by hand: declare it on a settings field (hbvpr.settings.option)")


@pytest.mark.parametrize("words,parser", [(w, p) for w, p in PARSERS if p.get_default("config_classes")],
                         ids=[" ".join(w) for w, p in PARSERS if p.get_default("config_classes")])
def test_nothing_given_is_the_dataclass_default(words, parser):
    argv, given = _minimal_argv(parser)
    args = parser.parse_args(argv)
    for cls in args.config_classes:
        config = config_from_args(cls, args)
        for f in dataclasses.fields(cls):
            if f.name not in given and f.default is not dataclasses.MISSING:
                assert getattr(config, f.name) == f.default, (words, cls.__name__, f.name)


def test_flags_reach_the_loop_and_map_fields():
    parser = dict((" ".join(w), p) for w, p in PARSERS)
    args = parser["loop"].parse_args(["SRC", "--exclude-recent", "7", "--sequence", "3", "--contrast", "0",
                                      "--threshold", "0.5", "--every", "2", "--stop", "9"])
    from hbvpr.maps.config import LoopConfig
    from hbvpr.vpr.sources import SourceOptions

    loop = config_from_args(LoopConfig, args)
    assert (loop.exclude_recent, loop.sequence, loop.contrast, loop.threshold, loop.threads) == (7, 3, 0, 0.5, 1)
    assert loop.contrast_window is None
    source = config_from_args(SourceOptions, args)
    assert (source.every, source.start, source.stop) == (2, None, 9.0)
    args = parser["map calibrate"].parse_args(["M", "S", "--tolerance", "3", "--precision", "0.9"])
    from hbvpr.maps.config import CalibrationConfig

    assert config_from_args(CalibrationConfig, args) == CalibrationConfig(precision=0.9)


def test_library_errors_name_fields_and_the_cli_shows_flags(capsys):
    from hbvpr.cli import main
    from hbvpr.errors import ConfigError
    from hbvpr.maps.config import LoopRunConfig, MapQueryConfig
    from hbvpr.maps.loop import LoopCloser

    class _Map:
        threshold = 0.5

        def __len__(self):
            return 0

    with pytest.raises(ConfigError, match=r"^exclude_recent must be an integer >= 0, got -1$") as err:
        LoopCloser(_Map(), exclude_recent=-1)
    assert err.value.fields == ("exclude_recent",)
    with pytest.raises(ConfigError, match=r"^contrast must be 0 \(none\) or an integer >= 2, got 1$"):
        LoopRunConfig(sequence=3, contrast=1).check()
    with pytest.raises(ConfigError, match=r"^k must be an integer >= 1, got 0$"):
        MapQueryConfig(k=0).check()
    flags = {"topic": "--topic", "start": "--start", "stop": "--stop", "threshold": "--threshold"}
    from hbvpr.vpr.sources import SourceOptions

    _Map.threshold = None
    for make, shown in [(lambda: SourceOptions(topic=" ").check(), "--topic must be a non-empty name, got ' '"),
                        (lambda: SourceOptions(start=5, stop=2).check(), "--stop (2) must be greater than --start (5)"),
                        (lambda: LoopCloser(_Map()), "give --threshold: the map holds no calibrated one (hbvpr map "
                                                     "calibrate)")]:
        with pytest.raises(ConfigError) as err:
            make()
        assert err.value.render(flags) == shown  # each field word once: the flag replaces only the setting
    # the same errors on the command line, before any model or source is opened
    assert main(["loop", "nowhere", "--exclude-recent", "-1", "--threshold", "0.5"]) == 2
    assert "hbvpr: error: --exclude-recent must be an integer >= 0, got -1" in capsys.readouterr().err
    assert main(["map", "query", "none.hbmap", "nowhere", "--k", "0"]) == 2
    assert "hbvpr: error: --k must be an integer >= 1, got 0" in capsys.readouterr().err
    assert main(["map", "calibrate", "none.hbmap", "nowhere", "--tolerance", "1", "--sequence", "2",
                 "--contrast", "1"]) == 2
    assert "hbvpr: error: --contrast must be 0 (none) or an integer >= 2, got 1" in capsys.readouterr().err
    assert main(["loop", "nowhere", "--tolerance", "-1", "--threshold", "0.5"]) == 2
    assert "hbvpr: error: --tolerance must be an integer >= 0, got -1" in capsys.readouterr().err
    from hbvpr.maps.config import TruthConfig
    from hbvpr.maps.truth import PlaceTruth

    with pytest.raises(ConfigError, match=r"^gt_meters must be a distance >= 0, got -2.0$"):
        PlaceTruth(meters=-2.0)  # PlaceTruth's meters is TruthConfig.gt_meters
    with pytest.raises(ConfigError) as err:
        PlaceTruth()
    assert err.value.render({"tolerance": "--tolerance", "gt_meters": "--gt-meters", "gt": "--gt"}) == \
        "ground truth needs --tolerance, --gt-meters or --gt"
    assert not TruthConfig().given and TruthConfig(gt=Path("g.npy")).check().given


# ---- 2. the literals, read from the source ----

def _setting_defaults() -> dict[str, set]:
    """Return setting name -> its non-trivial field defaults, over every dataclass a command is generated from."""
    out: dict[str, set] = {}
    for _, parser in PARSERS:
        for name, (_, field) in _fields(parser).items():
            value = field.default
            if value in (None, (), "") or isinstance(value, (bool, Path)):
                continue
            out.setdefault(name, set()).add(_key(value))
    return out


def _key(value):
    return (type(value).__name__, tuple(value) if isinstance(value, list) else value)


def _literal(node):
    if not isinstance(node, (ast.Constant, ast.Tuple, ast.List, ast.UnaryOp)):
        return None
    try:
        return ast.literal_eval(node)
    except ValueError:
        return None


def second_copies(source: str, defaults: dict[str, set]) -> list[tuple[int, str, object]]:
    """Return (line, setting, value) wherever ``source`` writes a setting's default literal outside ``option()``.

    Looked at: parameter defaults (``def f(exclude_recent=50)``), keyword arguments (``f(k=5)``), constants
    named like the setting (``EXCLUDE_RECENT = 50``) and argparse ``add_argument(..., default=X)`` for any
    X but None and ``argparse.SUPPRESS``.
    """
    hits = []
    tree = ast.parse(source)
    declared = {ast.unparse(node.args[0]) for node in ast.walk(tree) if isinstance(node, ast.Call) and node.args
                and ast.unparse(node.func).endswith("option")}  # a constant a field's option() takes as default

    def check(name, node, line):
        value = _literal(node)
        if name in defaults and value is not None and _key(value) in defaults[name]:
            hits.append((line, name, value))

    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            positional = a.posonlyargs + a.args
            pairs = list(zip(positional[len(positional) - len(a.defaults):], a.defaults))
            pairs += [(arg, d) for arg, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                check(arg.arg, d, d.lineno)
        elif isinstance(node, ast.Call):
            func = ast.unparse(node.func)
            if func.endswith("option"):
                continue
            for kw in node.keywords:
                if kw.arg is None:
                    continue
                check(kw.arg, kw.value, kw.value.lineno)
                if func.endswith("add_argument") and kw.arg == "default" and ast.unparse(kw.value) not in (
                        "None", "argparse.SUPPRESS"):
                    hits.append((kw.value.lineno, "add_argument default", ast.unparse(kw.value)))
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                name = getattr(t, "id", None) or getattr(t, "attr", None)
                if name and node.value is not None and name not in declared:
                    check(name.lower(), node.value, node.lineno)
    return hits


def test_the_scan_finds_second_copies():
    """The scan itself can fail: each way of writing a default twice is reported."""
    defaults = {"exclude_recent": {_key(50)}, "k": {_key(5)}, "velocities": {_key((1.0,))}}  # K = 5: not a hit
    source = ("EXCLUDE_RECENT = 50\n"
              "def f(m, exclude_recent=50, *, k=5, velocities=(1.0,)):\n    pass\n"
              "g(k=5)\n"
              "p.add_argument('--n', type=int, default=3)\n"
              "ok = option(50, 'declared here')\n"
              "fine(k=LOOP.k, exclude_recent=49)\n"
              "p.add_argument('--m', default=None)\n"
              "K = 5\n"
              "field = option(K, 'a constant declared for its field')\n")
    assert [(line, name) for line, name, _ in second_copies(source, defaults)] == [
        (1, "exclude_recent"), (2, "exclude_recent"), (2, "k"), (2, "velocities"), (4, "k"),
        (5, "add_argument default")]


def test_each_default_is_written_once_in_src():
    defaults = _setting_defaults()
    assert defaults["exclude_recent"] == {_key(50)} and defaults["k"] == {_key(5)}  # the names the issue names
    assert {"sequence", "precision", "every", "model", "index", "batch_size", "threads"} <= set(defaults)
    found = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        for line, name, value in second_copies(path.read_text(), defaults):
            key = (rel, name, value if not isinstance(value, list) else tuple(value))
            if key not in ALLOWED:
                found.append(f"src/hbvpr/{rel}:{line}: {name} = {value!r}")
    assert not found, "defaults written a second time (derive them from the settings field):\n" + "\n".join(found)


def test_the_allowed_copies_still_exist():
    """An entry of ALLOWED that no longer matches anything must go (the list stays honest)."""
    defaults = _setting_defaults()
    seen = set()
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        seen |= {(rel, name, value) for _, name, value in second_copies(path.read_text(), defaults)}
    assert set(ALLOWED) <= seen, set(ALLOWED) - seen
