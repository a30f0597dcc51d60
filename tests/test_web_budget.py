"""The viewer's frame-time budget arithmetic (static/budget.js) under node: no browser, no GPU.

Skipped where node is missing. The browser tests (tests/test_web_viewer.py) check the same logic end to end.
"""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

NODE = shutil.which("node")
BUDGET_JS = Path(__file__).resolve().parents[1] / "src" / "ppo_nerf" / "web" / "static" / "budget.js"
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def run_js(body: str):
    """Runs `body` (an async function body with budget.js's exports in scope) and returns what it returns."""
    script = f"import * as B from {json.dumps(BUDGET_JS.as_uri())};\n" \
             f"const out = await (async () => {{ {body} }})();\nconsole.log(JSON.stringify(out));"
    res = subprocess.run([NODE, "--input-type=module", "-e", script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_scale_holds_the_budget_and_clamps_at_the_minimum():
    out = run_js("""
      const per = (b) => ({ a: 0, b });
      const fit = B.chooseScale({ cost: per(1e-4), fullPixels: 400 * 400, budgetMs: 4, minScale: 0.05 });
      const cheap = B.chooseScale({ cost: per(1e-6), fullPixels: 400 * 400, budgetMs: 33, minScale: 0.05 });
      // SwiftShader: ~0.13 ms per pixel, even 5 % of 400x400 is over a 33 ms budget
      const slow = B.chooseScale({ cost: per(0.13), fullPixels: 400 * 400, budgetMs: 33, minScale: 0.05 });
      // a fixed cost per frame over the budget: no scale holds it
      const fixed = B.chooseScale({ cost: { a: 40, b: 1e-9 }, fullPixels: 400 * 400, budgetMs: 33, minScale: 0.05 });
      const part = B.chooseScale({ cost: { a: 17, b: 1e-4 }, fullPixels: 400 * 400, budgetMs: 33, minScale: 0.05 });
      const unknown = B.chooseScale({ cost: null, fullPixels: 100, budgetMs: 33, minScale: 0.1 });
      const sticky = B.chooseScale({ cost: per(1e-4), fullPixels: 400 * 400, budgetMs: 4, minScale: 0.05, current: 0.52 });
      return { fit, cheap, slow, fixed, part, unknown, sticky };
    """)
    assert out["fit"]["scale"] == pytest.approx(0.5) and not out["fit"]["overBudget"]
    assert out["fit"]["predictedMs"] == pytest.approx(4.0)
    assert out["cheap"]["scale"] == 1 and not out["cheap"]["overBudget"]
    assert out["slow"]["scale"] == 0.05 and out["slow"]["overBudget"]
    assert out["fixed"]["scale"] == 0.05 and out["fixed"]["overBudget"]
    assert out["part"]["scale"] == pytest.approx(1.0)  # 17 + 16 ms
    assert out["unknown"]["scale"] == 0.1
    assert out["sticky"]["scale"] == 0.52  # within the hysteresis: no change


def test_cost_model_learns_each_pass():
    out = run_js("""
      const c = new B.CostModel();
      c.observe([{ key: "ppo/policy", px: 100 }], 10);                      // 0.1 ms per block
      c.observe([{ key: "ppo/policy", px: 100 }, { key: "ppo/march", px: 400 }], 30); // march takes the rest
      const first = { policy: c.estimate("ppo/policy"), march: c.estimate("ppo/march") };
      c.observe([{ key: "ppo/march", px: 400 }], 40);   // twice the estimate: up at once
      const up = c.estimate("ppo/march");
      c.observe([{ key: "ppo/march", px: 400 }], 20);   // half of it: a quarter of the way down
      const f = new B.FrameModel();
      const none = B.frameCost(f, c, "uniform", 1);
      const passes = B.frameCost(f, c, "ppo", 2);
      // SwiftShader-like: 100 px in 300 ms, 40000 px in 70 s
      f.observe("ppo/2", 100, 300);
      f.observe("ppo/2", 40000, 70000);
      const frames = B.frameCost(f, c, "ppo", 2);
      f.observe("occupancy/1", 400, 40);
      return { first, up, down: c.estimate("ppo/march"), none, passes, frames, one: B.frameCost(f, c, "occupancy", 1),
        over: B.chooseScale({ cost: frames, fullPixels: 40000, budgetMs: 33, minScale: 0.05 }) };
    """)
    assert out["first"]["policy"] == pytest.approx(0.1) and out["first"]["march"] == pytest.approx(0.05)
    assert out["up"] == pytest.approx(0.1) and out["down"] == pytest.approx(0.0875)
    assert out["none"] is None
    assert out["passes"] == {"a": 0, "b": pytest.approx(0.0875 + 0.1 / 4)}
    assert out["frames"]["a"] == pytest.approx(300 - 100 * 69700 / 39900) and out["frames"]["b"] == pytest.approx(69700 / 39900)
    assert out["one"] == {"a": 0, "b": pytest.approx(0.1)}
    assert out["over"]["overBudget"] and out["over"]["scale"] == 0.05


def test_frames_are_tiles_and_batches_hold_the_budget():
    out = run_js("""
      const c = new B.CostModel();
      const first = B.planFrame({ mode: "ppo", width: 70, height: 40, block: 4 }, c, 33);
      const firstBatch = B.takeBatch(first, 0, c, 33);
      c.msPerPx.set("ppo/policy", 0.01);
      c.msPerPx.set("ppo/march", 0.001);
      const plan = B.planFrame({ mode: "ppo", width: 300, height: 200, block: 2 }, c, 33);
      const area = (pass) => plan.filter((d) => d.pass === pass).reduce((a, d) => a + d.w * d.h, 0);
      const b = B.takeBatch(plan, 0, c, 33);
      const rest = B.takeBatch(plan, b.end, c, 33);
      return { first: first.map((d) => [d.pass, d.w, d.h]), firstEnd: firstBatch.end, policyArea: area("policy"),
        marchArea: area("march"), sides: [...new Set(plan.map((d) => d.pass + ":" + Math.max(d.w, d.h)))],
        batch: b, rest, n: plan.length, order: plan.map((d) => d.pass).join(",") };
    """)
    # nothing known: 32-pixel tiles, and the first draw goes alone
    assert out["first"][0] == ["policy", 18, 10] and out["first"][1][0] == "march"
    assert out["firstEnd"] == 1
    assert out["policyArea"] == 150 * 100 and out["marchArea"] == 300 * 200  # every block and pixel once
    assert "policy:32" in out["sides"] and "march:128" in out["sides"]      # sqrt(33 / cost), a power of two
    assert out["order"].rindex("policy") < out["order"].index("march")      # the masks exist before the march
    assert out["batch"]["estimateMs"] <= 33 and out["batch"]["end"] > 1
    assert out["rest"]["end"] > out["batch"]["end"]


def test_jitter_and_median():
    out = run_js("""
      const js = Array.from({ length: 16 }, (_, k) => B.jitter(k));
      const m = new B.MedianWindow(3);
      [5, 1, 9, 7].forEach((x) => m.push(x));
      const e = new B.MedianWindow(3);
      return { js, median: m.median(), empty: e.median(), sizes: B.scaledSize(400, 300, 0.01) };
    """)
    assert out["js"][0] == [0, 0]  # the first frame of an accumulation is the exact one
    pts = out["js"][1:]
    assert all(-0.5 <= x < 0.5 and -0.5 <= y < 0.5 for x, y in pts)
    assert len({tuple(p) for p in pts}) == len(pts)
    assert abs(sum(x for x, _ in pts) / len(pts)) < 0.1 and abs(sum(y for _, y in pts) / len(pts)) < 0.1
    assert out["median"] == 7 and out["empty"] is None
    assert out["sizes"] == {"width": 4, "height": 3}
