#!/usr/bin/env python3
"""Regenerates tests/analyze/fixtures.json: p samples with scipy's entropy and two-sample KS
results, which the Rust `analyze` must match to 1e-9.

    python3 examples/make_analyze_fixtures.py        # needs: pip install numpy scipy
"""

import json
import pathlib

import numpy as np
from scipy import stats

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "analyze" / "fixtures.json"


def main():
    rng = np.random.default_rng(20261213)
    cases = []
    sizes = [(5, 3), (12, 12), (40, 7), (150, 20), (64, 64), (9, 200)]
    for k, (m, n) in enumerate(sizes):
        # Execution phase near 1, completion phase near 0, with overlap in some cases.
        spread = [0.05, 0.2, 0.35][k % 3]
        execution = np.clip(rng.normal(0.9, spread, m), 0, 1).round(6)
        completion = np.clip(rng.normal(0.1, spread, n), 0, 1).round(6)
        # A few identical values, since simulated p is often clamped to 0 or 1.
        if k % 2:
            execution[:2] = 1.0
            completion[:1] = 0.0
        ks = stats.ks_2samp(execution, completion)
        everything = np.concatenate([execution, completion])
        entropies = {}
        for bins, base in [(10, 2.0), (20, np.e), (5, 10.0)]:
            counts, _ = np.histogram(everything, bins=bins, range=(0.0, 1.0))
            entropies[f"{bins}:{base}"] = float(stats.entropy(counts, base=base))
        cases.append(
            {
                "execution": execution.tolist(),
                "completion": completion.tolist(),
                "ks": float(ks.statistic),
                "pvalue": float(ks.pvalue),
                "entropy": entropies,
            }
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"scipy": __import__("scipy").__version__, "cases": cases}, indent=1) + "\n")
    print(f"wrote {len(cases)} cases to {OUT}")


if __name__ == "__main__":
    main()
