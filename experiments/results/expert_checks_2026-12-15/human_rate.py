import json, sys
from envs import demos as D
out = {}
for task in ("reach_target_dual", "saucepan_to_hob"):
    d = D.generate(task, num_demos=20, seed=1000, max_attempts=20, allow_fewer=True,
                   expert_options={"human": {}})
    out[task] = {"stats": dict(D.generate.last_stats), "lengths": [x.length for x in d],
                 "ok_seeds": sorted(x.seed for x in d)}
    print(task, out[task]["stats"], flush=True)
json.dump(out, open(sys.argv[1], "w"), indent=1)
