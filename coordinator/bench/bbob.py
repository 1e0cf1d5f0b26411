#!/usr/bin/env python3
"""Our CMA-ES beside pycma on COCO's BBOB suite, with the same budget and restarts.

Both run IPOP-CMA-ES with their defaults (lambda = 4 + 3 ln n, active CMA, pycma's stopping
rules), from the problem's initial solution with sigma0 = 2 (the [-5, 5] box / 5), restarting
with twice the population until the budget of 1e4 x n evaluations is spent or f - f_opt is
below 1e-8. Ours runs in `coordinator ask-tell`, a JSON-lines pipe. For each function and
dimension the script reports the fraction of the 51 targets f_opt + 10^[2, 1.8, ..., -8] that
each reached (over the instances), and the expected running time (ERT) to 1e-8: the
evaluations spent over all instances, divided by the instances that reached it.

    python3 -m venv /tmp/bbob && /tmp/bbob/bin/pip install cma coco-experiment numpy
    cargo build --release -p coordinator
    /tmp/bbob/bin/python coordinator/bench/bbob.py --dims 2,5,10,20 --instances 1-5 \
        --coordinator target/release/coordinator --out bbob.json

`--optimizer ours` or `pycma` runs one side only (run both at once on two cores), and
`--report a.json b.json` prints the table of two result files.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import warnings

import numpy as np

warnings.filterwarnings("ignore")
TARGETS = 10.0 ** np.arange(2, -8.01, -0.2)


class Tracked:
    """The problem, counting evaluations and the first evaluation at which each target falls."""

    def __init__(self, problem, fopt, budget):
        self.problem, self.fopt, self.budget = problem, fopt, budget
        self.evaluations = 0
        self.hits = [None] * len(TARGETS)

    def __call__(self, x):
        f = float(self.problem(x))
        self.evaluations += 1
        precision = f - self.fopt
        for i, t in enumerate(TARGETS):
            if self.hits[i] is None and precision <= t:
                self.hits[i] = self.evaluations
        return f

    def done(self):
        return self.hits[-1] is not None or self.evaluations >= self.budget


def optimum(problem):
    with tempfile.TemporaryDirectory() as d:
        cwd = os.getcwd()
        os.chdir(d)
        try:
            problem._best_parameter("print")
            x = np.loadtxt("._bbob_problem_best_parameter.txt", ndmin=1)
        finally:
            os.chdir(cwd)
    return float(problem(x))


def run_pycma(f, x0, seed):
    import cma

    popsize = 4 + int(3 * np.log(len(x0)))
    restart = 0
    while not f.done():
        opts = {
            "popsize": popsize,
            "maxfevals": f.budget - f.evaluations,
            "ftarget": f.fopt + 1e-8,
            "seed": seed * 1000 + restart + 1,
            "verbose": -9,
        }
        es = cma.CMAEvolutionStrategy(list(x0), 2.0, opts)
        while not es.stop() and not f.done():
            xs = es.ask()
            es.tell(xs, [f(x) for x in xs])
        popsize *= 2
        restart += 1


def run_ours(f, x0, seed, binary):
    p = subprocess.Popen([binary, "ask-tell"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    start = {
        "x0": list(map(float, x0)),
        "sigma0": 2.0,
        "options": {
            "seed": seed,
            "restarts": 100,
            "stop": {"max_evaluations": int(f.budget), "target_fitness": f.fopt + 1e-8},
        },
    }
    p.stdin.write(json.dumps(start) + "\n")
    p.stdin.flush()
    while True:
        msg = json.loads(p.stdout.readline())
        if "ask" not in msg:
            break
        if f.done():
            p.stdin.write('{"stop": true}\n')
            p.stdin.flush()
            break
        fit = [f(x) for x in msg["ask"]]
        p.stdin.write(json.dumps({"tell": fit}) + "\n")
        p.stdin.flush()
    p.stdin.close()
    p.wait()


def main():
    a = argparse.ArgumentParser()
    a.add_argument("--optimizer", choices=["ours", "pycma"])
    a.add_argument("--dims", default="2,5,10,20")
    a.add_argument("--instances", default="1-5")
    a.add_argument("--functions", default="1-24")
    a.add_argument("--coordinator", default="target/release/coordinator")
    a.add_argument("--out")
    a.add_argument("--report", nargs=2)
    args = a.parse_args()
    if args.report:
        return report(*args.report)
    import cocoex

    options = f"dimensions: {args.dims} instance_indices: {args.instances} function_indices: {args.functions}"
    results = []
    for problem in cocoex.Suite("bbob", "", options):
        n = problem.dimension
        f = Tracked(problem, optimum(problem), 10_000 * n)
        seed = problem.id_instance
        if args.optimizer == "pycma":
            run_pycma(f, problem.initial_solution, seed)
        else:
            run_ours(f, problem.initial_solution, seed, args.coordinator)
        results.append(
            {"function": problem.id_function, "dimension": n, "instance": problem.id_instance,
             "evaluations": f.evaluations, "hits": f.hits}
        )
        print(problem.id, f.evaluations, sum(h is not None for h in f.hits), file=sys.stderr, flush=True)
        # Written after every problem, so a stopped run keeps what it measured.
        with open(args.out, "w") as out:
            json.dump({"optimizer": args.optimizer, "results": results}, out)


def summary(path):
    data = json.load(open(path))
    table = {}
    for r in data["results"]:
        key = (r["function"], r["dimension"])
        t = table.setdefault(key, {"reached": 0, "pairs": 0, "spent": 0, "solved": 0})
        t["reached"] += sum(h is not None for h in r["hits"])
        t["pairs"] += len(r["hits"])
        final = r["hits"][-1]
        t["spent"] += final if final is not None else r["evaluations"]
        t["solved"] += final is not None
    return data["optimizer"], table


def report(a, b):
    (na, ta), (nb, tb) = summary(a), summary(b)
    print(f"| f | n | targets {na} | targets {nb} | ERT 1e-8 {na} | ERT 1e-8 {nb} |")
    print("|---|---|---|---|---|---|")
    ert = lambda t: t["spent"] / t["solved"] if t["solved"] else float("inf")
    totals = {na: [0, 0], nb: [0, 0]}
    wins = {na: 0, nb: 0}
    for key in sorted(ta):
        x, y = ta[key], tb[key]
        for name, t in ((na, x), (nb, y)):
            totals[name][0] += t["reached"]
            totals[name][1] += t["pairs"]
        ex, ey = ert(x), ert(y)
        if ex < ey:
            wins[na] += 1
        elif ey < ex:
            wins[nb] += 1
        fmt = lambda e: "-" if e == float("inf") else f"{e:.0f}"
        print(f"| f{key[0]} | {key[1]} | {x['reached'] / x['pairs']:.2f} | {y['reached'] / y['pairs']:.2f} | {fmt(ex)} | {fmt(ey)} |")
    for name in (na, nb):
        r, p = totals[name]
        print(f"{name}: targets reached {r / p:.3f}, lower ERT on {wins[name]} of {len(ta)} function-dimensions")


if __name__ == "__main__":
    main()
