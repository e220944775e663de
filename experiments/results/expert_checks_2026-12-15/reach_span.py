import json, numpy as np
from experiments.diagnostics.data_check import ACTION_NAMES
z = np.load("demos/reach_target_dual.npz")
L = z["lengths"].astype(int)
A = np.concatenate([z["actions"][i, :L[i]] for i in range(len(L))])
print("task", str(z["task"]), "demos", len(L), "lengths", L.tolist(), "transitions", len(A))
print("expert_options", json.loads(str(z["config"])).get("expert_options"))
mn, mx = A.min(0), A.max(0)
span = mx - mn
print(f"{'dim':10s} {'min':>7s} {'max':>7s} {'span':>6s} {'%range':>6s} {'std':>6s}")
for j, n in enumerate(ACTION_NAMES):
    print(f"{n:10s} {mn[j]:7.3f} {mx[j]:7.3f} {span[j]:6.3f} {100*span[j]/2:6.1f} {A[:,j].std():6.3f}")
print("dims with span < 20% of range (span < 0.4):", [ACTION_NAMES[j] for j in np.where(span < 0.4)[0]])
