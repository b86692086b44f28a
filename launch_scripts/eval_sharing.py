"""``covis eval sharing``: the paper's Fig. 5, planning with and without the neighbours' maps.

The ``sparse`` world: a 30 m x 20 m floor whose southern part (``y`` below the textured floor's
edge, 2.5 m) carries no features, while the north has a textured floor, crates and a wall.
Agent ``a0`` flies along the textured north (y = 4); agent ``a1`` starts and ends in the
featureless south (y = -3), 26 m apart. Both are perception-aware (the paper's planner
setting, as in ``covis eval planning``). With sharing (``share_maps = true``, the default) each
agent plans on the union of its own and its neighbour's aligned maps; without it only on its
own map: ``a1`` then cannot know that features lie to its north. Everything else is equal,
and the two methods fly the same seeds.

Per run and agent: the time spent in the featureless region (true position), the time with
fewer than the VIO's ``min_features`` landmarks in view (blind), VIO failures, whether it
reached its goal and its final error; tables give means with 95 % confidence intervals over
runs (50 per method by default) and the paired change. The figure shows the first seed's
flights side by side (the paper's Fig. 5).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import (
    Progress,
    add_common_arguments,
    fmt_ci,
    mean_ci,
    open_run_folder,
    paired_ci,
    proportion_ci,
    run_tasks,
    runs_of,
    workers_of,
)
from launch_scripts.eval_flight import FlightTask, agent_values, fly
from launch_scripts.eval_planning import agent_config, time_limit_s

WORLD = "sparse"
METHODS = ("no sharing", "sharing")


def featureless_region(world: str = WORLD) -> tuple[tuple[float, float], tuple[float, float]]:
    """The part of the ground south of the textured floor patch: ``((x0, y0), (x1, y1))``.

    Read from the world file (the ground texture's region), so the figure follows the world.
    """
    from sim_world.worlds import load_world

    spec = load_world(world)
    floor = next(t for t in spec.textures if t.surface == "floor" and t.region_min_m is not None)
    lo, hi = spec.bounds_min_m, spec.bounds_max_m
    return (float(lo[0]), float(lo[1])), (float(hi[0]), float(floor.region_min_m[1]))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, runs=50, runs_help="per method")


def make_tasks(args: argparse.Namespace) -> tuple[list[FlightTask], dict[str, Any]]:
    n = runs_of(args, quick_runs=1)
    limit = 20.0 if args.quick else time_limit_s(WORLD)
    region = featureless_region()
    base = agent_config("aware", None, 100)
    configs = {m: dataclasses.replace(base, behaviour=dataclasses.replace(base.behaviour, share_maps=m == "sharing"))
               for m in METHODS}
    tasks = [FlightTask(WORLD, args.seed + k, m, configs[m], time_limit_s=limit, region_xy=region, keep_trace=k == 0)
             for k in range(n) for m in METHODS]
    info = {"world": WORLD, "runs_per_method": n, "time_limit_s": limit, "featureless_region_xy": region,
            "k_perc": base.planner.k_perc}
    return tasks, info


def run(args: argparse.Namespace) -> BenchReport:
    tasks, info = make_tasks(args)
    folder = open_run_folder("sharing", args)
    outcomes = run_tasks(fly, tasks, workers=workers_of(args), progress=Progress("eval sharing", len(tasks)))
    runs = [o.value for o in outcomes if o.ok]
    folder.save_raw(runs)
    failures = [{"seed": t.seed, "label": t.label, "error": o.error} for t, o in zip(tasks, outcomes, strict=True)
                if not o.ok]
    report = summarize(runs, info)
    if failures:
        report.notes.append(f"{len(failures)} runs failed to execute and are excluded (results.json 'failures')")
    figures(folder, runs)
    folder.write(report, config=info, runs=[{k: v for k, v in r.items() if k != "trace"} for r in runs],
                 seed=args.seed, publish=args.publish, extra={"failures": failures})
    report.notes.append(f"run folder: {folder.path}")
    return report


def _group(runs, method):
    return sorted((r for r in runs if r["label"] == method), key=lambda r: r["seed"])


def summarize(runs: list[dict[str, Any]], info: dict[str, Any]) -> BenchReport:
    t = Table("sparse world, per run (mean [95 % CI]): featureless = true position in the featureless region; "
              "blind = fewer than min_features landmarks in view",
              ["method", "agent", "runs", "featureless s", "blind s", "VIO failures", "reached goal %",
               "final error m", "visible", "flight s"])
    figs: dict[str, Any] = {"featureless_region_xy": info["featureless_region_xy"],
                            "time_limit_s": info["time_limit_s"]}
    for m in METHODS:
        g = _group(runs, m)
        if not g:
            continue
        for i in range(len(g[0]["agents"])):
            s = {"featureless_s": mean_ci(agent_values(g, "region_s", i)),
                 "blind_s": mean_ci(agent_values(g, "blind_s", i)),
                 "vio_failures": mean_ci(agent_values(g, "vio_failures", i)),
                 "reached_goal": proportion_ci(sum(r["agents"][i]["reached_goal"] for r in g), len(g)),
                 "final_error_m": mean_ci(agent_values(g, "final_error_m", i)),
                 "visible": mean_ci(agent_values(g, "mean_visible", i)),
                 "runs_with_vio_failure": sum(r["agents"][i]["vio_failures"] > 0 for r in g)}
            agent = g[0]["agents"][i]["agent"]
            figs[f"{m}.{agent}"] = s
            t.add(m, agent, len(g), fmt_ci(s["featureless_s"], 1), fmt_ci(s["blind_s"], 1), fmt_ci(s["vio_failures"]),
                  fmt_ci(s["reached_goal"], 0, 100.0), fmt_ci(s["final_error_m"]), fmt_ci(s["visible"], 1),
                  fmt_ci(mean_ci([r["duration_s"] for r in g]), 1))
    change = Table("sharing - no sharing, paired by seed (mean [95 % CI])",
                   ["agent", "featureless s", "blind s", "VIO failures", "final error m"])
    a, b = _group(runs, "no sharing"), _group(runs, "sharing")
    seeds = sorted({r["seed"] for r in a} & {r["seed"] for r in b})
    a = [r for r in a if r["seed"] in seeds]
    b = [r for r in b if r["seed"] in seeds]
    if seeds:
        for i in range(len(a[0]["agents"])):
            d = {k: paired_ci(agent_values(a, k, i), agent_values(b, k, i))
                 for k in ("region_s", "blind_s", "vio_failures", "final_error_m")}
            agent = a[0]["agents"][i]["agent"]
            figs[f"change.{agent}"] = d
            change.add(agent, fmt_ci(d["region_s"], 1), fmt_ci(d["blind_s"], 1), fmt_ci(d["vio_failures"]),
                       fmt_ci(d["final_error_m"]))
    report = BenchReport("eval sharing", [t, change], figs)
    report.notes.append(f"featureless region (x, y) from {info['featureless_region_xy'][0]} to "
                        f"{info['featureless_region_xy'][1]} m; a1 starts and ends inside it")
    return report


def figures(folder, runs: list[dict[str, Any]]) -> None:
    from launch_scripts.eval_plots import topview_figure, world_scene

    panels = []
    for m in METHODS:
        traced = [r for r in _group(runs, m) if "trace" in r]
        if traced:
            r = traced[0]
            a1 = r["agents"][-1]
            panels.append((r["trace"], f"{m} (seed {r['seed']}): {a1['agent']} {a1['region_s']:.1f} s in the "
                                       f"featureless region, {a1['vio_failures']} VIO failures"))
    if panels:
        topview_figure(folder.figure_path("sharing-topview"), panels, world_scene(WORLD),
                       suptitle="sparse world (featureless south): with and without the neighbour's map")
