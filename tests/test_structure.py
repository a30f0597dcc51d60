"""How data moves at run time (docs/architecture.md, "Where a ray goes", "Where a training step goes").

The rules a test can hold, next to test_layers.py's rules about imports:

1. No sampler or agent keeps training data between two calls: a training step leaves their
   attributes as it found them (the agent's learning state aside), and the rollout travels as a
   return value from ``sample_train`` to ``PPOAgent.update``.
3. One ``SceneSpace`` per model: the model owns the box; fields, samplers, the grid and the agent
   hold that same object and register no box of their own.
5. One home for the volume-rendering maths: alpha from density, transmittance and early termination
   are written in ``rendering.py`` only, and the bin helpers in ``samplers/bins.py`` only.
6. A neural bundle is keyed by the model's own names: its reader builds the model from the manifest's
   config through ``pipeline.build_model`` and loads the tensors by their ``state_dict`` names; no
   component config is built by hand in web/ (test_web_export.py holds the names).
8. Product and scaffolding apart (docs/architecture.md, "Product and scaffolding"): nothing under src/
   imports Playwright, the shipped viewer carries no benchmark hook, the exit codes' numbers are written
   in ``exit_codes.py`` only, and no function in src/ is over 80 lines.
"""

import ast
import re
from pathlib import Path

import pytest
import torch

import ppo_nerf
from ppo_nerf.configs import PRESETS, preset
from ppo_nerf.pipeline import build_model
from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.ppo_agent import PPOAgent

ROOT = Path(ppo_nerf.__file__).parent
SOURCES = sorted(ROOT.rglob("*.py"))
AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def small_model(name: str):
    cfg = preset(name)
    if cfg.model.field_type == "ngp":
        cfg.model.ngp.grid.log2_hashmap_size = 12
        cfg.model.ngp.grid.max_resolution = 64
    cfg.model.sampler.occupancy.resolution = 16
    cfg.model.sampler.ppo.occupancy.resolution = 16
    cfg.model.sampler.ppo.rollout_rays = 32
    cfg.model.sampler.ppo.update_every = 1
    torch.manual_seed(0)
    return build_model(cfg, AABB).train()


def toy_rays(n: int = 48):
    g = torch.Generator().manual_seed(1)
    o = torch.randn(n, 3, generator=g)
    o = 3 * o / o.norm(dim=-1, keepdim=True)
    d = -o + 0.2 * torch.randn(n, 3, generator=g)
    return make_ray_bundle(o, d / d.norm(dim=-1, keepdim=True), AABB)


def attributes(module: torch.nn.Module) -> dict[str, object]:
    """A module's own plain attributes (not its parameters, buffers or submodules, which are its
    model state), each by identity: what a hidden hand-over between calls would change."""
    skip = {"_parameters", "_buffers", "_modules", "training", "_non_persistent_buffers_set"}
    return {k: id(v) for k, v in vars(module).items() if k not in skip and not k.startswith("_forward")
            and not k.endswith("_hooks") and not k.endswith("_hooks_with_kwargs")}


def training_step(model, step: int) -> None:
    rays, bg = toy_rays(), torch.ones(48, 3)
    target = torch.rand(48, 3, generator=torch.Generator().manual_seed(step))
    out = model.training_forward(rays, bg, progress=0.5)
    model.training_loss(out, target).backward()
    if model.grid is not None:
        model.grid.update(step, model.density_fn)
    if model.agent is not None:
        model.agent.update(out["rollout"], model.field, target, bg, step)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_a_training_step_leaves_no_data_on_samplers_or_agents(name):
    model = small_model(name)
    holders = [m for m in model.modules() if isinstance(m, (Sampler, PPOAgent))]
    assert holders, f"{name}: no sampler found"
    before = {id(m): attributes(m) for m in holders}
    for step in (1, 2):
        training_step(model, step)
    for m in holders:
        assert attributes(m) == before[id(m)], f"{name}: {type(m).__name__} changed its attributes in a training step"
    # the agent learns (its optimizer state), but holds no tensors of the batch it learned from
    if model.agent is not None:
        assert model.agent.optimizer.state, "the agent's update did not run"


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_one_scene_space_per_model(name):
    model = small_model(name)
    spaces = {id(m.space) for m in model.modules() if m is not model and isinstance(getattr(m, "space", None),
                                                                                     ppo_nerf.space.SceneSpace)}
    assert spaces <= {id(model.space)}, f"{name}: a component holds a SceneSpace other than the model's"
    assert model.space.aabb is model.aabb  # the box moves with the model (.to(device))
    boxes = [k for k, _ in model.named_buffers() if k.rpartition(".")[2] == "aabb"]
    assert boxes == ["aabb"], f"{name}: box buffers besides the model's: {boxes}"


def _source_lines(pattern: str, exclude: set[str]) -> list[str]:
    found = []
    for path in SOURCES:
        rel = str(path.relative_to(ROOT))
        if rel in exclude:
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(pattern, code):
                found.append(f"{rel}:{i}: {line.strip()}")
    return found


def test_alpha_transmittance_and_early_termination_live_in_rendering():
    home = {"rendering.py"}
    assert not _source_lines(r"1(\.0)?\s*-\s*torch\.exp\(|\bexpm1\(", home), "alpha from density outside rendering.py"
    assert not _source_lines(r"\bcumprod\(|exclusive_cumprod", home), "transmittance outside rendering.py"
    assert not _source_lines(r"register_buffer\(\s*[\"']aabb", {"models.py"}), "a box buffer outside models.py"


def _definitions() -> dict[str, list[str]]:
    defs: dict[str, list[str]] = {}
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                defs.setdefault(node.name, []).append(str(path.relative_to(ROOT)))
    return defs


@pytest.mark.parametrize("name,home", [
    ("alpha_from_density", "rendering.py"), ("render_weights", "rendering.py"), ("terminate_early", "rendering.py"),
    ("transmittance_dense", "rendering.py"), ("composite_dense", "rendering.py"),
    ("uniform_bins", "samplers/bins.py"), ("pack_dense", "samplers/bins.py"), ("all_bins", "samplers/bins.py"),
])
def test_one_home_per_helper(name, home):
    assert _definitions().get(name) == [home]


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names.add(node.module or "")
    return names


def test_nothing_installed_imports_playwright():
    found = [str(p.relative_to(ROOT)) for p in SOURCES
             if any(m == "playwright" or m.startswith("playwright.") for m in _imported_modules(p))]
    assert not found, f"Playwright is test and benchmark scaffolding (tests/headless.py), imported by: {found}"


def test_the_shipped_viewer_has_no_benchmark_hook():
    static = ROOT / "web" / "static"
    files = sorted(p for p in static.iterdir() if p.is_file())
    assert files, "no web static files found"
    hooked = [f"{p.name}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
              if "benchmark" in line.lower()]
    assert not hooked, f"benchmark code in the shipped viewer (it belongs in benchmarks/frame_benchmark.js): {hooked}"
    root = ROOT.parents[1]
    if (root / "benchmarks").is_dir():  # a source checkout: the hook and the driver are where they moved
        assert (root / "benchmarks" / "frame_benchmark.js").is_file() and (root / "tests" / "headless.py").is_file()


def test_exit_code_numbers_live_in_exit_codes():
    numbers = {130, 143}
    found = sorted({str(p.relative_to(ROOT)) for p in SOURCES for node in ast.walk(ast.parse(p.read_text()))
                    if isinstance(node, ast.Constant) and type(node.value) is int and node.value in numbers})
    assert found == ["exit_codes.py"], f"the exit codes 130/143 written outside exit_codes.py: {found}"
    defined = sorted(f"{p.relative_to(ROOT)}: {t.id}" for p in SOURCES for node in ast.walk(ast.parse(p.read_text()))
                     if isinstance(node, ast.Assign) for t in ast.walk(node.targets[0])
                     if isinstance(t, ast.Name) and t.id.startswith("EXIT_"))
    assert not defined, f"exit codes defined outside exit_codes.py: {defined}"


def test_no_function_over_80_lines():
    long = sorted(f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
                  for p in SOURCES for node in ast.walk(ast.parse(p.read_text()))
                  if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                  and node.end_lineno - node.lineno + 1 > 80)
    assert not long, f"functions over 80 lines: {long}"


def test_every_choice_is_a_literal_checked_at_construction():
    """House part 4: each choice of a config is a ``Literal`` (no string setting is checked by hand), and
    a value outside it is refused when the config is made, with the class and the setting named."""
    import dataclasses
    import typing

    from ppo_nerf.choices import Choices, choices_of
    from ppo_nerf.configs import ModelConfig, RunConfig, SamplerConfig
    from ppo_nerf.encodings.hash_grid import HashGridConfig
    from ppo_nerf.errors import PPONeRFError
    from ppo_nerf.fields.ngp import NGPFieldConfig
    from ppo_nerf.rl.rewards import REWARDS
    from ppo_nerf.samplers.ppo_config import PPOSamplerConfig

    free_strings = {("RunConfig", "method"), ("RunConfig", "data"), ("RunConfig", "device")}  # names and paths

    def walk(cls):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                yield from walk(hints[f.name])
            elif hints[f.name] is str:
                yield cls.__name__, f.name
        if choices_of(cls):
            assert issubclass(cls, Choices), f"{cls.__name__} has Literal settings but no check"

    assert set(walk(RunConfig)) <= free_strings
    assert choices_of(PPOSamplerConfig)["reward"] == tuple(REWARDS)
    for cls, name in [(SamplerConfig, "kind"), (ModelConfig, "field_type"), (PPOSamplerConfig, "advantage"),
                      (NGPFieldConfig, "mlp_backend"), (HashGridConfig, "backend")]:
        with pytest.raises(PPONeRFError, match=f"{cls.__name__}.{name}: unknown 'bogus'; choose one of"):
            cls(**{name: "bogus"})


def test_the_bundle_reader_builds_no_component_config_by_hand():
    """web/'s neural-bundle code reaches the model through ``pipeline.build_model`` of a ``ModelConfig``;
    no field, grid or agent config is spelled out field by field (a new setting would need an edit)."""
    hand_built = re.compile(r"\b(NGPFieldConfig|HashGridConfig|OccupancyGridConfig|PPOSamplerConfig|NGPField|PPOAgent)\(")
    for name in ("bundle.py", "export.py", "model_state.py"):
        text = (ROOT / "web" / name).read_text()
        assert not hand_built.findall(text), f"web/{name}: {hand_built.findall(text)}"
    assert "pipeline.build_model(" in (ROOT / "web" / "bundle.py").read_text()
