"""The pieces every script repeats (single-file design) must stay identical: a drifted copy fails here."""

import ast
import pathlib

import pytest

from conftest import ROOT, SCRIPTS

SHARED = [
    "ATARI_SETTINGS",
    "atari_rom",
    "check_env_id",
    "VecEnv",
    "variance_scaling_",
    "same_padding",
    "pad_same",
    "ChannelLayerNorm",
    "HadamaxBlock",
    "Hadamax",
    "NatureEncoder",
    "ImpalaEncoder",
    "MLPEncoder",
    "make_encoder",
    "check_shared_args",
    "tune_malloc",
    "pick_device",
    "set_precision",
    "save_atomically",
    "load_checkpoint",
    "rng_states",
    "set_rng_states",
    "srank",
    "representation_metrics",
    "GameRecorder",
    "evaluate",
    "EVAL_FLAGS",
    "load_saved_model",
    "final_evaluation",
    "GELU_SIGMOID_SCALE",
    "FUSED_INDUCTOR_OPTIONS",
    "_pool_tiles",
    "_layer_norm",
    "hadamax_pool_forward",
    "hadamax_pool_backward",
    "HadamaxPool",
    "FusedHadamaxBlock",
    "fuse_hadamax_blocks",
    "open_run_logs",
    "crossed",
    "format_duration",
    "print_progress",
    "save_model",
    "usable_cpus",
    "set_threads",
    "provenance",
    "ALE_PY_TESTED",
    "check_ale_py",
    "env_options",
]
# Shared by all but Rainbow, whose evaluation plays with the noise off (and its MLP on one thread).
SHARED_BUT_RAINBOW = ["evaluate_saved_model"]
# The uniform replay memory of DQN and C51.
SHARED_DQN_C51 = ["available_memory", "ReplayBuffer", "linear_schedule", "steps_due", "spawn_streams"]
SHARED_ARGS = [
    "exp_name",
    "seed",
    "torch_deterministic",
    "cuda",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "capture_video",
    "save_model",
    "eval_model",
    "eval_episodes",
    "env_id",
    "encoder",
    "hadamard",
    "maxpool",
    "activation",
    "depth",
    "precision",
    "checkpoint_every",
    "resume",
    "track_representation",
    "representation_every",
    "repeat_action_probability",
    "full_action_space",
    "env_threads",
]


def definitions(path: pathlib.Path) -> dict[str, str]:
    """Top-level classes, functions and assignments by name, with each Args field (and its docstring)."""
    source = path.read_text()
    tree = ast.parse(source)
    found = {}
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            found[node.name] = ast.get_source_segment(source, node)
        elif isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            found[node.targets[0].id] = ast.get_source_segment(source, node)
        if isinstance(node, ast.ClassDef) and node.name == "Args":
            body = node.body
            for i, item in enumerate(body):
                if isinstance(item, ast.AnnAssign):
                    doc = body[i + 1] if i + 1 < len(body) and isinstance(body[i + 1], ast.Expr) else None
                    found[f"Args.{item.target.id}"] = ast.get_source_segment(source, item) + (
                        "\n" + ast.get_source_segment(source, doc) if doc else ""
                    )
    return found


def present_scripts():
    return [s for s in SCRIPTS if (ROOT / s).exists()]


def test_the_main_script_defines_every_shared_piece():
    defs = definitions(ROOT / "pqn_hadamax.py")
    assert set(SHARED) <= set(defs)
    assert {f"Args.{name}" for name in SHARED_ARGS} <= set(defs)


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s != "pqn_hadamax.py"])
def test_shared_pieces_are_identical(script):
    if not (ROOT / script).exists():
        pytest.fail(f"{script} is missing")
    reference, other = definitions(ROOT / "pqn_hadamax.py"), definitions(ROOT / script)
    for name in SHARED + [f"Args.{a}" for a in SHARED_ARGS]:
        assert name in other, f"{script} lacks {name}"
        assert other[name] == reference[name], f"{name} in {script} differs from pqn_hadamax.py"


def test_no_script_imports_another_project_file():
    local = {p.stem for p in ROOT.glob("*.py")} | {"tools", "tests", "conftest"}
    for script in present_scripts():
        for node in ast.walk(ast.parse((ROOT / script).read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else ([node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            )
            for name in names:
                assert name.split(".")[0] not in local, f"{script} imports {name}"


@pytest.mark.parametrize(
    "script, names",
    [
        ("dqn_hadamax.py", SHARED_BUT_RAINBOW),
        ("c51_hadamax.py", SHARED_BUT_RAINBOW),
        ("c51_hadamax.py", SHARED_DQN_C51),
    ],
)
def test_pieces_shared_by_some_scripts_are_identical(script, names):
    reference = definitions(ROOT / ("pqn_hadamax.py" if names is SHARED_BUT_RAINBOW else "dqn_hadamax.py"))
    other = definitions(ROOT / script)
    for name in names:
        assert name in reference and name in other, name
        assert other[name] == reference[name], f"{name} in {script} differs"


def test_every_script_has_the_same_sections_in_the_same_order():
    """Args, the algorithm, the Hadamax encoder, main(), then the machinery; the map at the top names them."""
    for script in SCRIPTS:
        source = (ROOT / script).read_text()
        names = [n.name for n in ast.parse(source).body if isinstance(n, (ast.ClassDef, ast.FunctionDef))]
        first = {
            name: names.index(name)
            for name in (
                "Args",
                "make_network",
                "HadamaxBlock",
                "main",
                "VecEnv",
                "make_encoder",
                "final_evaluation",
                "fuse_hadamax_blocks",
            )
        }
        assert list(first) == sorted(first, key=first.get), (script, first)
        assert source.index("# Map of this file") < source.index("\nimport ")
        assert source.rstrip().endswith('if __name__ == "__main__":\n    main()')
