"""The code's shape: module and function sizes, the import graph (every import, those inside functions too), and
which kernels compile a backward pass."""

import ast
import dataclasses
import functools
import importlib
import pkgutil
import re
from pathlib import Path

import warp as wp

import nonprehensile.kernels

REPO = Path(__file__).resolve().parents[1]
TAPED_KERNELS = {
    "nonprehensile.kernels.control": {"compute_joint_torques"},
    "nonprehensile.kernels.observations": {"compute_observations", "add_observation_noise"},
    "nonprehensile.kernels.rewards": {"compute_rewards"},
}
"""The kernels a ``wp.Tape`` runs through (tests/test_differentiable.py, test_observations.py, test_rewards.py)."""


def _modules() -> dict[str, Path]:
    found = {"nonprehensile.cli": REPO / "cli.py"}
    for folder, package in ((REPO / "nonprehensile", "nonprehensile"), (REPO / "kernels", "nonprehensile.kernels")):
        for path in folder.rglob("*.py"):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


MODULES = _modules()


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module, *(f"{node.module}.{a.name}" for a in node.names)}
        elif isinstance(node, ast.ImportFrom):  # relative: kernels/ import each other as .world etc.
            names.add(f"nonprehensile.kernels.{node.module}")
    return names


def _own(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


GRAPH = {
    m: {o for n in _imports(p) if n.startswith("nonprehensile") and (o := _own(n)) not in (None, m)}
    for m, p in MODULES.items()
}
THIRD_PARTY = {
    m: {n.split(".")[0] for n in _imports(p) if not n.startswith("nonprehensile")} for m, p in MODULES.items()
}


@functools.cache
def _level(module: str, path: tuple[str, ...] = ()) -> int:
    assert module not in path, "import cycle: " + " -> ".join((*path[path.index(module) :], module))
    return 1 + max((_level(d, (*path, module)) for d in GRAPH[module]), default=0)


def _reaches(module: str) -> set[str]:
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += GRAPH[m]
    return seen


MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 100
"""Outside kernels/: a kernel is one thread's whole work, read top to bottom."""


def test_no_module_is_too_long_and_no_function_outside_the_kernels():
    long_modules, long_functions = [], []
    for name, path in MODULES.items():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append(f"{name}: {len(text.splitlines())} lines")
        if name.startswith("nonprehensile.kernels"):
            continue
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long_functions.append(f"{name}.{node.name}: {lines} lines")
    assert not long_modules and not long_functions, long_modules + long_functions


def test_the_import_graph_has_no_cycle():
    assert max(_level(m) for m in MODULES) >= 5  # the graph was read at all


def test_deploy_imports_nothing_that_imports_warp_or_torch_and_stands_below_evaluate_and_train():
    deploy = [m for m in MODULES if m.split(".")[:2] == ["nonprehensile", "deploy"]]
    assert len(deploy) >= 4
    for m in deploy:
        heavy = {r: THIRD_PARTY[r] & {"warp", "torch", "newton"} for r in _reaches(m)}
        assert not any(heavy.values()), {r: h for r, h in heavy.items() if h}
        assert _level(m) < min(_level("nonprehensile.tools.evaluate"), _level("nonprehensile.train.runner"))


def test_the_tools_that_run_a_policy_take_it_from_the_policies_room_not_from_training():
    # eval, play, export and deploy-sim read checkpoints through nonprehensile.policies; train/ writes them
    for m in ("nonprehensile.tools.evaluate", "nonprehensile.tools.play", "nonprehensile.tools.export",
              "nonprehensile.tools.deploy_sim", "nonprehensile.policies"):  # fmt: skip
        training = {r for r in _reaches(m) if r.startswith("nonprehensile.train")}
        assert not training, (m, training)


def test_the_kernels_import_nothing_of_nonprehensile_but_config_and_layout():
    kernels = [m for m in MODULES if m.startswith("nonprehensile.kernels")]
    above = {m: {d for d in GRAPH[m] if not d.startswith(("nonprehensile.kernels", "nonprehensile.config"))}
             - {"nonprehensile.layout"} for m in kernels}  # fmt: skip
    assert not any(above.values()), above


def test_every_launcher_parameter_is_typed():
    untyped = []
    for m in (m for m in MODULES if m.startswith("nonprehensile.kernels")):
        for node in ast.walk(ast.parse(MODULES[m].read_text())):
            if isinstance(node, ast.FunctionDef) and node.name.startswith("launch"):
                args = node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                untyped += [f"{m}.{node.name}({a.arg})" for a in args if a.annotation is None]
    assert not untyped, untyped


def _kernels(tree: ast.Module):
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            if any(ast.unparse(d.func if isinstance(d, ast.Call) else d) == "wp.kernel" for d in node.decorator_list):
                yield node


def test_kernel_parameters_sit_under_in_and_out_comments_and_outputs_end_in_out():
    """mujoco_warp's convention: ``# In:``, ``# In/Out:`` and ``# Out:`` groups, every pure output named ``*_out``."""
    bad, count = [], 0
    for m in (m for m in MODULES if m.startswith("nonprehensile.kernels")):
        lines = MODULES[m].read_text().splitlines()
        for node in _kernels(ast.parse("\n".join(lines))):
            count += 1
            section = None
            for arg in node.args.args:
                between = lines[arg.lineno - 2].strip()  # the line above the parameter
                if between.startswith("# "):
                    section = between.split(":")[0].split(" (")[0][2:]
                if section not in ("In", "In/Out", "Out"):
                    bad.append(f"{m}.{node.name}({arg.arg}): no # In / # In/Out / # Out comment above it")
                    break
                if section == "Out" and not arg.arg.endswith("_out"):
                    bad.append(f"{m}.{node.name}({arg.arg}): an output not named *_out")
    assert count >= 15 and not bad, bad


def test_only_the_taped_kernels_compile_a_backward_pass():
    seen = set()
    for info in pkgutil.iter_modules(nonprehensile.kernels.__path__):
        module = importlib.import_module(f"nonprehensile.kernels.{info.name}")
        for name, kernel in vars(module).items():
            if not isinstance(kernel, wp.Kernel) or kernel.module.name != module.__name__:
                continue
            backward = kernel.options.get("enable_backward", kernel.module.options.get("enable_backward", True))
            taped = name in TAPED_KERNELS.get(module.__name__, ())
            assert backward == taped, f"{module.__name__}.{name}: enable_backward is {backward}"
            seen.add((module.__name__, name))
    assert {(m, k) for m, ks in TAPED_KERNELS.items() for k in ks} <= seen


def test_the_runner_walks_the_phases_without_branching_on_them():
    # each phase's work lives in train/phases.py behind one set of verbs; the loop stays short
    from nonprehensile.train.distill import PHASES

    tree = ast.parse(MODULES["nonprehensile.train.runner"].read_text())
    branches = [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Compare)
        and all(isinstance(op, ast.Eq | ast.NotEq) for op in node.ops)
        and any(isinstance(c, ast.Constant) and c.value in PHASES for c in [node.left, *node.comparators])
    ]
    assert not branches, f"runner.py compares a phase by name at lines {branches}"
    learn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "learn")
    assert learn.end_lineno - learn.lineno + 1 < 60


def _env_reads(tree: ast.AST) -> set[tuple[int, str]]:
    """(line, attribute) of every ``env.X`` and ``<…>.env.X`` read: the names tools give an Env (or the VecEnv that
    wraps one, whose surface is the same contract)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            v = node.value
            if (isinstance(v, ast.Name) and v.id == "env") or (isinstance(v, ast.Attribute) and v.attr == "env"):
                found.add((node.lineno, node.attr))
    return found


def test_no_tool_reads_the_env_past_its_documented_surface():
    # the task's model and data (kernels/task.py) are the env's own; tools read Env.SURFACE (views, scene, ...)
    from nonprehensile.task.env import Env

    allowed = set(Env.SURFACE) | {"env"}  # env.env: a VecEnv's wrapped env
    examples = {f"examples/{p.name}": p for p in (REPO / "examples").glob("*.py")}
    tools = {m: p for m, p in MODULES.items() if m != "nonprehensile.task.env" and ".kernels" not in m}
    bad, seen = [], 0
    for name, path in {**tools, **examples}.items():
        for line, attr in _env_reads(ast.parse(path.read_text())):
            seen += 1
            if attr not in allowed:
                bad.append(f"{name}:{line}: env.{attr}")
    assert seen > 100 and not bad, bad


def test_the_env_holds_a_dozen_attributes_and_its_surface_exists():
    from nonprehensile.task.env import Env, TaskViews

    tree = ast.parse(MODULES["nonprehensile.task.env"].read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Env")
    held = {t.attr for n in ast.walk(cls) if isinstance(n, ast.Assign | ast.AnnAssign)
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
            if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"}  # fmt: skip
    assert len(held) <= 12, sorted(held)
    missing = [a for a in Env.SURFACE if not hasattr(Env, a) and a not in held]
    assert not missing, missing
    assert {"obs", "stage", "target", "hover_point"} <= {f.name for f in dataclasses.fields(TaskViews)}


TASK_LAUNCHER_TYPES = {"TaskModel", "TaskData", "WorldKinematics"}
"""What a task launcher takes; besides, a reset's launchers take which worlds (``flags: wp.array``) and the scene
they write (``ResetScene``, an output)."""


def test_every_task_launcher_takes_the_model_the_data_and_the_kinematics():
    tree = ast.parse(MODULES["nonprehensile.kernels.task"].read_text())
    launchers = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("launch_")]
    bad = []
    for f in launchers:
        for a in f.args.args:
            kind = ast.unparse(a.annotation)
            ok = kind in TASK_LAUNCHER_TYPES or (a.arg, kind) in {("flags", "wp.array"), ("scene", "ResetScene")}
            if not ok:
                bad.append(f"{f.name}({a.arg}: {kind})")
    assert len(launchers) >= 12 and not bad, bad
    # and no task launcher is left in the kernel modules themselves
    kernel_modules = [m for m in MODULES if m.startswith("nonprehensile.kernels.") and not m.endswith(".task")]
    others = [f"{m}.{n.name}" for m in kernel_modules
              for n in ast.parse(MODULES[m].read_text()).body
              if isinstance(n, ast.FunctionDef) and n.name.startswith("launch_")]  # fmt: skip
    assert set(others) <= {
        "nonprehensile.kernels.contact.launch_read_world_state",
        "nonprehensile.kernels.world.launch_track_solver_pools",
    }, others  # the scene's own


ROOMS = ("config", "kernels", "sim", "task", "policies", "train", "tools", "deploy")
"""The folders of nonprehensile, by concern (README, "Layout"); ``kernels`` installs as ``nonprehensile.kernels``."""


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ROOMS else module


def test_the_rooms_stack_without_a_back_arrow_and_few_modules_stand_loose():
    rooms: dict[str, set[str]] = {}
    for m, deps in GRAPH.items():
        rooms.setdefault(_room(m), set()).update(_room(d) for d in deps if _room(d) != _room(m))

    @functools.cache
    def floor(room: str, path: tuple[str, ...] = ()) -> int:
        assert room not in path, "rooms import each other: " + " -> ".join((*path[path.index(room) :], room))
        return 1 + max((floor(d, (*path, room)) for d in rooms.get(room, ())), default=0)

    assert max(floor(r) for r in rooms) <= 9
    assert floor("tools") > floor("train") > floor("policies") > floor("sim") > floor("kernels")
    loose = sorted(p.name for p in (REPO / "nonprehensile").glob("*.py"))
    assert len(loose) <= 8, loose


def test_the_expert_reads_the_env_through_the_teachers_observation():
    # as rsl_rl's teachers read their privileged group: no view of the scene, and of the env's views only that one
    text = MODULES["nonprehensile.policies.expert"].read_text()
    views = set(re.findall(r"env\.views\.(\w+)", text))
    assert views == {"teacher_obs"} and "scene.views" not in text and "env.data" not in text, views
