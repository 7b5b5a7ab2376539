"""Reproduce the paper's Figs. 1-3 and the ablations (the same as `jaxhybrid reproduce`)."""
import argparse

import jaxhybrid

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=None, help="TOML overrides (default: the paper case)")
    ap.add_argument("--out", default="runs/reproduce")
    args = ap.parse_args()
    result = jaxhybrid.reproduce(args.config, out=args.out, progress=True)
    print(result.metrics[["run", "status", "peak_xi_m", "peak_force_err_N", "peak_eqv"]].to_string(index=False))
