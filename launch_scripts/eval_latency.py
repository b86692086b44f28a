"""``covis eval latency``: the swarm over a real network path, with delay and message loss.

Real processes over Zenoh, not lockstep. Two parts:

1. **Transport** (:mod:`launch_scripts.eval_latency_probe`): one-way latency p50/p95/p99 of each
   message kind agents exchange (``FeatureMap``, ``TrajectoryPlan``, ``AgentStatus``) between
   2, 4 and 8 agent processes, for maps of 100, 1,000 and 10,000 features.
2. **Impairment**: for each one-way delay (0, 20, 100, 300 ms, jitter 10 % of the delay) and
   receive-side message loss (0 %, 10 %), a swarm flight as ``covis launch`` makes it (``covis
   sim`` and one ``covis agent`` per vehicle, each its own process, MAVLink to the simulated
   vehicles) whose agent-to-agent traffic runs through the user-space TCP delay proxy
   (:mod:`launch_scripts.delay_proxy`; the kernel here has no netem). Topology: every agent
   talks to the world server directly (its own VIO, depth and vehicle are on board: no radio in
   between), and to every other agent over one proxied link (agent ``j`` connects to the
   proxy in front of agent ``i < j``); gossip scouting is off, so no agent finds a direct path
   around the proxy. Loss drops whole neighbour messages in the receiving agent above the
   transport (``covis agent --eval-rx-loss``), since dropping bytes of a TCP stream would break
   its framing rather than lose a message.

Per flight, from the run records: the age of the neighbours' maps when aligned and of their
trajectories when planned against (receiver's clock minus the map's stamp or the plan's start),
the alignment error (the relative position of the two agents, from each one's corrected estimate,
reconstructed from the world's VIO truth and the agents' logged corrections, minus the true
relative position), the covisible landmarks, the closest approach (true positions at the camera
rate) and goal success. Every setting must stay safe (closest approach >= ``d_safe``); the notes
say where performance degrades.

``--quick``: the transport with 2 agents and 100 features for a few seconds, and one impaired
flight (100 ms, 10 % loss) of at most 30 s.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.planner_config import PlannerConfig
from agent.run_record import read_records
from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import Progress, add_common_arguments, open_run_folder

DELAYS_MS = (0.0, 20.0, 100.0, 300.0)
LOSSES = (0.0, 0.1)
JITTER_FRACTION = 0.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, runs=1, runs_help="flights per impairment setting")
    parser.add_argument("--world", default="room", help="world of the impaired flights (default room)")
    parser.add_argument("--agents", type=int, default=2, help="agents of the impaired flights (default 2)")
    parser.add_argument("--flight-s", type=float, default=None, help="longest flight (default 60 s; quick 30 s)")
    parser.add_argument("--delays-ms", type=float, nargs="+", default=None, help="one-way delays (ms)")
    parser.add_argument("--losses", type=float, nargs="+", default=None, help="message loss fractions")
    parser.add_argument("--transport-agents", type=int, nargs="+", default=None, help="agent counts (2 4 8)")
    parser.add_argument("--transport-features", type=int, nargs="+", default=None,
                        help="map sizes (100 1000 10000)")
    parser.add_argument("--transport-s", type=float, default=None, help="measurement window per setting (10 s)")
    parser.add_argument("--skip-transport", action="store_true", help="only the impaired flights")
    parser.add_argument("--skip-flights", action="store_true", help="only the transport latencies")


# --- impaired flights ------------------------------------------------------------------------


def impaired_flight(delay_ms: float, loss: float, *, world: str, n_agents: int, seed: int, flight_s: float,
                    run_dir: Path) -> dict[str, Any]:
    """One ``covis launch``-style flight with the agent-to-agent links through the delay proxy."""
    from launch_scripts import cmd_launch
    from launch_scripts.delay_proxy import DelayProxy, Impairment, LinkSpec

    parser = argparse.ArgumentParser()
    cmd_launch.add_arguments(parser)
    args = parser.parse_args(["--world", world, "--agents", str(n_agents), "--duration-s", str(flight_s),
                              "--seed", str(seed), "--run-dir", str(run_dir), "--quiet",
                              "--set", "transport.gossip_scouting=false", "--set", "transport.shared_memory=false"])
    plan = cmd_launch.make_plan(args)
    agents = list(plan.agent_argv)
    listen = {a: cmd_launch.free_tcp_port() for a in agents}
    pairs = [(i, j) for j in range(len(agents)) for i in range(j)]
    links = [LinkSpec(0, "127.0.0.1", listen[agents[i]]) for i, _ in pairs]
    imp = Impairment(delay_ms * 1e-3, JITTER_FRACTION * delay_ms * 1e-3)
    t0 = time.monotonic()
    with DelayProxy(links, imp, seed=seed) as proxy:
        argv = {a: [*v, "--zenoh-listen", f"tcp/127.0.0.1:{listen[a]}", "--eval-rx-loss", f"{loss:g}"]
                for a, v in plan.agent_argv.items()}
        for (_, j), port in zip(pairs, proxy.ports, strict=True):
            argv[agents[j]] += ["--zenoh-connect", f"tcp/127.0.0.1:{port}"]
        sim_argv = [*plan.sim_argv, "--set", "transport.gossip_scouting=false"]
        plan = dataclasses.replace(plan, agent_argv=argv, sim_argv=sim_argv)
        summary = cmd_launch.run(plan, flight_s, quiet=True)
        proxy_counters = dict(proxy.counters)
    out = flight_figures(Path(plan.run_dir), summary)
    out.update(delay_ms=delay_ms, loss=loss, jitter_ms=JITTER_FRACTION * delay_ms, proxy=proxy_counters,
               wall_s=time.monotonic() - t0, run_dir=str(plan.run_dir), exit_codes=summary.get("exit_codes"))
    return out


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def flight_figures(run_dir: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Ages, alignment error and the summary's figures of one flight (see the module docstring)."""
    map_age, plan_age, dropped = [], [], 0
    for a in summary["agents"]:
        path = run_dir / f"{a['agent']}.jsonl"
        if not path.exists():
            continue
        for r in read_records(path):
            if r["kind"] == "comm" and r.get("status") not in (None, "alone"):
                map_age += [x for x in r.get("map_age_s", []) if x is not None]
            elif r["kind"] == "plan" and r.get("decision") not in (None, "skip"):
                plan_age += [x for x in r.get("plan_age_s", []) if x is not None]
            elif r["kind"] == "end":
                dropped += sum(v for k, v in r.get("counters", {}).items() if k.startswith("rx_loss_dropped"))
    align = alignment_error(run_dir)
    d_safe = PlannerConfig().safety.d_safe_m
    return {
        "map_age_ms": {"p50": 1e3 * _pct(map_age, 50), "p95": 1e3 * _pct(map_age, 95), "n": len(map_age)},
        "plan_age_ms": {"p50": 1e3 * _pct(plan_age, 50), "p95": 1e3 * _pct(plan_age, 95), "n": len(plan_age)},
        "alignment": align,
        "mean_covisible": float(np.nanmean([a["mean_covisible"] for a in summary["agents"]])),
        "min_separation_m": summary["min_separation_m"], "d_safe_m": d_safe,
        "safe": bool(summary["min_separation_m"] >= d_safe),
        "reached": sum(a["reached_goal"] for a in summary["agents"]), "agents": len(summary["agents"]),
        "final_error_m": [a["final_error_m"] for a in summary["agents"]],
        "loss_dropped": int(dropped),
        "messages_received": sum(a["messages_received"] for a in summary["agents"]),
    }


def alignment_error(run_dir: Path) -> dict[str, float]:
    """Error of the agents' relative positions while all of them fly (see the module docstring).

    Agent i's corrected estimate at a frame is ``T_W_V,i(t) T_V_B`` with ``T_V_B`` from the
    world's record of its VIO (``p_est`` is that VIO in W through the initial ``T_W_V0``) and
    ``T_W_V,i(t)`` its latest logged correction (translation and yaw: the simulated frames are
    gravity-aligned).
    """
    sim = list(read_records(run_dir / "sim.jsonl")) if (run_dir / "sim.jsonl").exists() else []
    world = next((r for r in sim if r["kind"] == "world"), None)
    frames = [r for r in sim if r["kind"] == "frame"]
    nan = {"sep_rmse_m": math.nan, "rel_p50_m": math.nan, "rel_p95_m": math.nan, "frames": 0}
    if world is None or not frames:
        return nan
    agents = world["agents"]
    stamps = np.array([f["stamp_ns"] for f in frames], dtype=np.int64)
    p_true = np.array([f["p_true"] for f in frames])
    p_est = np.array([f["p_est"] for f in frames])
    T0 = np.array(world["T_W_V"])
    p_hat = np.full_like(p_est, np.nan)
    window = np.ones(len(frames), dtype=bool)
    for i, a in enumerate(agents):
        recs = list(read_records(run_dir / f"{a}.jsonl")) if (run_dir / f"{a}.jsonl").exists() else []
        comm = [r for r in recs if r["kind"] == "comm" and r.get("T_W_V_translation_m") is not None]
        phases = [r for r in recs if r["kind"] == "phase"]
        t_fly = next((p["t_ns"] for p in phases if p.get("mode") == "flying"), None)
        t_end = next((p["t_ns"] for p in phases if p.get("mode") in ("landing", "failed")), None)
        if not comm or t_fly is None:
            return nan
        window &= (stamps >= t_fly) & (stamps <= (t_end if t_end is not None else stamps[-1]))
        t_c = np.array([r["t_ns"] for r in comm], dtype=np.int64)
        k = np.searchsorted(t_c, stamps, side="right") - 1
        ok = k >= 0
        trans = np.array([r["T_W_V_translation_m"] for r in comm])[k.clip(0)]
        yaw = np.array([r["T_W_V_yaw_rad"] for r in comm])[k.clip(0)]
        yaw0 = math.atan2(T0[i][1, 0], T0[i][0, 0])
        q = p_est[:, i] - T0[i][:3, 3]
        c0, s0 = math.cos(-yaw0), math.sin(-yaw0)
        q_v = np.stack([c0 * q[:, 0] - s0 * q[:, 1], s0 * q[:, 0] + c0 * q[:, 1], q[:, 2]], axis=1)  # in V
        c, s = np.cos(yaw), np.sin(yaw)
        corr = np.stack([c * q_v[:, 0] - s * q_v[:, 1], s * q_v[:, 0] + c * q_v[:, 1], q_v[:, 2]], axis=1) + trans
        p_hat[ok, i] = corr[ok]
        window &= ok
    if not window.any() or len(agents) < 2:
        return {**nan, "frames": int(window.sum())}
    rel, sep = [], []
    for j in range(len(agents)):
        for i in range(j):
            r_hat = p_hat[window, j] - p_hat[window, i]
            r_true = p_true[window, j] - p_true[window, i]
            rel.append(np.linalg.norm(r_hat - r_true, axis=1))
            sep.append(np.linalg.norm(r_hat, axis=1) - np.linalg.norm(r_true, axis=1))
    rel_a, sep_a = np.concatenate(rel), np.concatenate(sep)
    return {"sep_rmse_m": float(np.sqrt(np.mean(sep_a**2))), "rel_p50_m": float(np.percentile(rel_a, 50)),
            "rel_p95_m": float(np.percentile(rel_a, 95)), "frames": int(window.sum())}


# --- the evaluation ---------------------------------------------------------------------------


def run(args: argparse.Namespace) -> BenchReport:
    from launch_scripts.eval_latency_probe import measure

    folder = open_run_folder("latency", args)
    quick = args.quick
    n_agents_t = args.transport_agents or ([2] if quick else [2, 4, 8])
    features_t = args.transport_features or ([100] if quick else [100, 1000, 10000])
    window_s = args.transport_s or (3.0 if quick else 10.0)
    delays = args.delays_ms or ([100.0] if quick else list(DELAYS_MS))
    losses = args.losses or ([0.1] if quick else list(LOSSES))
    flight_s = args.flight_s or (30.0 if quick else 60.0)
    runs_per = args.runs or 1
    transport_cells = [] if args.skip_transport else [(n, m) for n in n_agents_t for m in features_t]
    settings = [] if args.skip_flights else [(d, p, k) for d in delays for p in losses for k in range(runs_per)]
    progress = Progress("eval latency", len(transport_cells) + len(settings))
    transport = []
    for n, m in transport_cells:
        transport.append(measure(n, m, duration_s=window_s, settle_s=4.0 + 0.5 * n))
        progress.advance()
    flights = []
    for d, p, k in settings:
        try:
            flights.append(impaired_flight(d, p, world=args.world, n_agents=args.agents, seed=args.seed + k,
                                           flight_s=flight_s,
                                           run_dir=folder.path / f"flight-{d:g}ms-{100 * p:g}pct-{k}"))
            progress.advance()
        except Exception as err:  # a flight that cannot start is reported, the others still run
            flights.append({"delay_ms": d, "loss": p, "error": f"{type(err).__name__}: {err}"})
            progress.advance(failed=True)
    report = summarize(transport, flights)
    figures(folder, flights)
    config = {"jitter_fraction": JITTER_FRACTION, "world": args.world, "agents": args.agents, "flight_s": flight_s,
              "transport_window_s": window_s, "shared_memory": False, "delays_ms": delays, "losses": losses}
    folder.write(report, config=config, runs=flights, seed=args.seed, publish=args.publish,
                 extra={"transport": transport})
    report.notes.append(f"run folder: {folder.path}")
    return report


def summarize(transport: list[dict[str, Any]], flights: list[dict[str, Any]]) -> BenchReport:
    figs: dict[str, Any] = {}
    tables = []
    if transport:
        t = Table("transport: one-way latency between agent processes (ms, p50 / p95 / p99) and delivery",
                  ["agents", "map features", "FeatureMap", "TrajectoryPlan", "AgentStatus", "delivery maps/plans"])
        for r in transport:
            cells = [f"{r[k]['p50_ms']:.1f} / {r[k]['p95_ms']:.1f} / {r[k]['p99_ms']:.1f}"
                     for k in ("features", "trajectory", "status")]
            t.add(r["agents"], r["map_features"], *cells,
                  f"{r['features']['delivery']:.3f} / {r['trajectory']['delivery']:.3f}")
            figs[f"transport.{r['agents']}agents.{r['map_features']}features"] = {
                k: r[k] for k in ("features", "trajectory", "status")}
        tables.append(t)
    ok = [f for f in flights if "error" not in f]
    if flights:
        t = Table("impaired flights: agent-to-agent links through the delay proxy (jitter 10 % of the delay)",
                  ["delay ms", "loss %", "map age ms p50/p95", "plan age ms p50/p95", "rel. error m p50/p95",
                   "sep. RMSE m", "covisible", "min sep m", "safe", "reached", "dropped"])
        for f in flights:
            if "error" in f:
                t.add(f["delay_ms"], 100 * f["loss"], "failed to run: " + f["error"][:60], "", "", "", "", "", "", "",
                      "")
                continue
            al = f["alignment"]
            t.add(f["delay_ms"], 100 * f["loss"], f"{f['map_age_ms']['p50']:.0f} / {f['map_age_ms']['p95']:.0f}",
                  f"{f['plan_age_ms']['p50']:.0f} / {f['plan_age_ms']['p95']:.0f}",
                  f"{al['rel_p50_m']:.3f} / {al['rel_p95_m']:.3f}", al["sep_rmse_m"], f["mean_covisible"],
                  f["min_separation_m"], "yes" if f["safe"] else "NO", f"{f['reached']}/{f['agents']}",
                  f["loss_dropped"])
            figs[f"flight.{f['delay_ms']:g}ms.{100 * f['loss']:g}pct"] = {
                k: f[k] for k in ("map_age_ms", "plan_age_ms", "alignment", "mean_covisible", "min_separation_m",
                                  "safe", "reached", "agents", "loss_dropped", "final_error_m")}
        tables.append(t)
    report = BenchReport("eval latency", tables, figs)
    if ok:
        unsafe = [f for f in ok if not f["safe"]]
        report.notes.append("safety: " + ("every setting kept the closest approach at or above d_safe "
                                          f"({ok[0]['d_safe_m']} m)" if not unsafe else
                                          "BELOW d_safe at " + ", ".join(_label(f) for f in unsafe)))
        report.notes.append(degradation(ok))
    report.notes.append("ages: receiver's clock minus the map's stamp (VIO frame time) or the plan's start; they "
                        "include the publish period (maps 10 Hz) and, for kept plans, the time since they were made")
    return report


def _label(f: dict[str, Any]) -> str:
    return f"{f['delay_ms']:g} ms / {100 * f['loss']:g} % loss"


def degradation(flights: list[dict[str, Any]]) -> str:
    """Where the flights get worse than the unimpaired one: alignment error doubled, a goal missed,
    or the closest approach under d_safe."""
    base = [f for f in flights if f["delay_ms"] == 0 and f["loss"] == 0]
    ref = base[0]["alignment"]["rel_p95_m"] if base else min(f["alignment"]["rel_p95_m"] for f in flights)
    worse = []
    for f in sorted(flights, key=lambda f: (f["delay_ms"], f["loss"])):
        why = []
        if math.isfinite(ref) and f["alignment"]["rel_p95_m"] > 2.0 * max(ref, 0.02):
            why.append(f"alignment error p95 {f['alignment']['rel_p95_m']:.2f} m (unimpaired {ref:.2f} m)")
        if f["reached"] < f["agents"]:
            why.append(f"{f['agents'] - f['reached']} agent(s) missed the goal")
        if not f["safe"]:
            why.append("closer than d_safe")
        if why:
            worse.append(f"{_label(f)}: " + ", ".join(why))
    return "degradation: " + ("; ".join(worse) if worse else "none measured at these settings")


def figures(folder, flights: list[dict[str, Any]]) -> None:
    ok = [f for f in flights if "error" not in f]
    if not ok:
        return
    from launch_scripts.topview import _matplotlib

    plt = _matplotlib()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), dpi=110)
    for p, marker in ((0.0, "o-"), (0.1, "s--")):
        g = sorted((f for f in ok if abs(f["loss"] - p) < 1e-9), key=lambda f: f["delay_ms"])
        if not g:
            continue
        d = [max(f["delay_ms"], 1.0) for f in g]
        lab = f"{100 * p:g} % loss"
        axes[0].plot(d, [f["map_age_ms"]["p95"] for f in g], marker, label=f"maps, {lab}")
        axes[0].plot(d, [f["plan_age_ms"]["p95"] for f in g], marker, alpha=0.6, label=f"plans, {lab}")
        axes[1].plot(d, [f["alignment"]["rel_p95_m"] for f in g], marker, label=lab)
        axes[2].plot(d, [f["min_separation_m"] for f in g], marker, label=lab)
    axes[2].axhline(ok[0]["d_safe_m"], c="r", lw=0.8, label="d_safe")
    for ax, yl in zip(axes, ("age p95 (ms)", "relative position error p95 (m)", "closest approach (m)"),
                      strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("one-way delay (ms; 0 drawn at 1)")
        ax.set_ylabel(yl)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder.figure_path("latency"))
    plt.close(fig)
