import json, time, numpy as np
from envs import demos as D
out = {}
for hand in ("right", "random"):
    t0 = time.time()
    d = D.generate("saucepan_to_hob", num_demos=40, seed=0, max_attempts=40, allow_fewer=True,
                   expert_options={"hand": hand}, verbose=True)
    st = dict(D.generate.last_stats)
    ok = sorted(x.seed for x in d)
    hands = {x.seed: ("left" if x.actions[:, 14].max() > 0 else "right") for x in d}
    out[hand] = {"stats": st, "ok_seeds": ok, "failed": sorted(set(range(40)) - set(ok)),
                 "hands_of_successes": hands, "lengths": [x.length for x in d], "s": time.time() - t0}
    print(hand, st, "failed", out[hand]["failed"], flush=True)
import sys; json.dump(out, open(sys.argv[1], "w"), indent=1)
