"""Identifying feedback on random 2-D problems no fixture has, against the same planner's
nominal plan (exact plant, identify false, same seed), one line per problem.

    python3 deploy/random_feedback.py SEED COUNT      (B=path/to/ablation-planner)

Each problem: 40-140 points over 3-12 mm, 1-3 Gaussian or box lobes 0.3-1.8 mm deep, the
floor 0.1-0.5 mm below the objective, random tissue; the plant's beta and phi each within
+-20 % of it, noise 0 or 0.01 mm; graph search (k_f 2e3) or nonlinear, 200 cuts. A problem
whose ratio exceeds 2 or whose final estimate is over 3 % off is written to bad_SEED_N.json.
"""
import json, random, subprocess, sys, math
import os
B = os.environ.get("B", "target/release/ablation-planner")
rng = random.Random(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
def problem():
    n = rng.randint(40, 140)
    L = rng.uniform(3.0, 12.0)
    x0 = rng.uniform(-3, 0)
    xs = [x0 + L * i / (n - 1) for i in range(n)]
    lobes = [(rng.uniform(x0 + 0.2 * L, x0 + 0.8 * L), rng.uniform(0.3, 2.0), rng.uniform(0.3, 1.8)) for _ in range(rng.randint(1, 3))]
    shape = rng.choice(["gauss", "box"])
    zd = []
    for x in xs:
        d = 0.0
        for c, w, a in lobes:
            if shape == "gauss":
                d -= a * math.exp(-((x - c) / w) ** 2)
            elif abs(x - c) < w:
                d = min(d, -a)
        zd.append(0.0 if d > -0.05 else d)
    gap = rng.uniform(0.1, 0.5)
    beta, phi = rng.uniform(2.0, 4.0), rng.uniform(1.0, 2.5)
    return {"grid": {"x": xs}, "objective": zd, "constraint": [z - gap for z in zd],
            "tissue": {"beta": beta, "phi": phi}}, (n, round(L, 2), shape, len(lobes), round(gap, 2))
def run(job):
    p = subprocess.run([B, "plan"], input=json.dumps(job), capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        return None, p.stderr[-300:]
    return json.loads(p.stdout), None
for t in range(int(sys.argv[2]) if len(sys.argv) > 2 else 10):
    prob, desc = problem()
    kind = rng.choice(["graph-search", "nonlinear-opt"])
    pl = {"kind": kind, "max_cuts": 200}
    if kind == "graph-search": pl["k_f"] = 2000
    db, dp = rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)
    noise = rng.choice([0.0, 0.01])
    tb, tp = prob["tissue"]["beta"], prob["tissue"]["phi"]
    seed = rng.randint(1, 100)
    nom, e1 = run({"problem": prob, "seed": seed, "planner": pl, "control": {"mode": "feedback", "identify": False, "plant": {"beta": tb, "phi": tp}}})
    fb, e2 = run({"problem": prob, "seed": seed, "planner": pl, "control": {"mode": "feedback", "identify": True, "plant": {"beta": tb * (1 + db), "phi": tp * (1 + dp), "noise_std": noise}}})
    if e1 or e2:
        print("ERROR", desc, kind, e1, e2, flush=True); continue
    m0, m1 = nom["metrics"], fb["metrics"]
    idn = fb.get("identification", {})
    err = max(abs(idn.get("beta", 0) / (tb * (1 + db)) - 1), abs(idn.get("phi", 0) / (tp * (1 + dp)) - 1))
    ratio = m1["mse"] / max(m0["mse"], 2e-4)
    if err > 0.03 or ratio > 2:
        json.dump({"problem": prob, "seed": seed, "planner": pl, "plant": {"beta": tb * (1 + db), "phi": tp * (1 + dp), "noise_std": noise}}, open(f"bad_{sys.argv[1]}_{t}.json", "w"))
    print(f"{t} {desc} {kind:13s} db {db:+.2f} dp {dp:+.2f} n {noise} | viol {m1['violating_points']} nomviol {m0['violating_points']} mse {m1['mse']:.3e} nom {m0['mse']:.3e} ratio {ratio:.2f} err_final {100*err:.2f}% cuts {len(fb['cuts'])}", flush=True)
