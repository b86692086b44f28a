"""After :func:`agent.warmup.warm_up`, flying compiles nothing more (a fresh process).

A kernel that the warm-up misses is compiled (or loaded from numba's cache) in the first
planning or communication step that needs it, which overruns the step's budget in flight.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from conftest import REPO

_SCRIPT = textwrap.dedent("""
    import json, sys
    import numba.core.registry
    from agent.agent_config import AgentConfig
    from agent.warmup import warm_up

    def dispatchers():
        out = {}
        for name, mod in list(sys.modules.items()):
            if mod is None or not (name.startswith("agent.") or name.startswith("protocol.")):
                continue
            for attr, obj in vars(mod).items():
                if isinstance(obj, numba.core.registry.CPUDispatcher):
                    out[f"{obj.py_func.__module__}.{obj.py_func.__name__}"] = len(obj.signatures)
        return out

    warm_up(AgentConfig())
    from launch_scripts.eval_planning import agent_config
    from launch_scripts.lockstep import LockstepConfig, run_lockstep
    before = dispatchers()
    aware = agent_config("aware", None, 100, None)
    run_lockstep(LockstepConfig(world="room", n_agents=3, seed=4, duration_s=4.0, agent=aware))
    after = dispatchers()
    print(json.dumps({"before": before, "after": after}))
""")


def test_a_flight_after_the_warm_up_compiles_no_agent_or_protocol_kernel():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    before, after = res["before"], res["after"]
    assert len(before) >= 10  # the planner's, alignment's and codec's kernels were all found
    grown = {k: (before.get(k, 0), n) for k, n in after.items() if n > before.get(k, 0)}
    assert not grown, f"compiled in flight (signatures before, after): {grown}"
