"""Make saucepan demos whose expert always grasps with one hand (``hand="right"``), seeds 0..9,
to separate the left/right multimodality of demos/saucepan_to_hob.npz from other causes.
The per-seed timing draws do not depend on the hand, so lengths equal the default file's.
(~1 min on the 2-core CPU.)

python -m experiments.diagnostics.make_fixed_hand_demos --hand right --out /tmp/diag/pan_right10.npz
"""

from __future__ import annotations

import argparse

from envs import demos as demo_lib


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--hand", default="right", choices=("left", "right"))
    ap.add_argument("--num-demos", type=int, default=10)
    ap.add_argument("--out", default="/tmp/diag/pan_right10.npz")
    args = ap.parse_args(argv)
    d = demo_lib.generate("saucepan_to_hob", num_demos=args.num_demos, seed=0, batch_size=args.num_demos,
                          expert_options={"hand": args.hand}, verbose=True)
    demo_lib.save(args.out, d)
    print(args.hand, [x.length for x in d], demo_lib.generate.last_stats)


if __name__ == "__main__":
    main()
