"""What checking a checkpoint's SHA-256 costs when a model is loaded.

Run ``python benchmarks/bench_checkpoint.py`` (``--threads 1`` on a shared machine). For every
checkpoint of a shipped model it prints the median over ``--repeats`` runs of

* ``torch.load(..., weights_only=True)`` alone (what loading cost without the digest);
* :func:`~sbi_grasp.nets.checkpoint.payload_digest` of the loaded payload (the check added);
* :func:`~sbi_grasp.nets.checkpoint.load_checkpoint` end to end (read, check, build the module);

and the same for ``load_trained`` of the whole model folder.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.models_store import load_trained, shipped_model_dir  # noqa: E402
from sbi_grasp.nets.checkpoint import load_checkpoint, payload_digest  # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="packed_6dof")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = shipped_model_dir(args.model)
    print(f"{'file':<16} {'MB':>5} {'torch.load ms':>14} {'digest ms':>10} {'share':>6} "
          f"{'load_checkpoint ms':>19}")
    for path in sorted(root.glob("*.pt")):
        payload = torch.load(path, weights_only=True)
        t_load = _median_ms(lambda p=path: torch.load(p, weights_only=True), args.repeats)
        t_digest = _median_ms(lambda p=payload: payload_digest(p), args.repeats)
        t_full = _median_ms(lambda p=path: load_checkpoint(p), args.repeats)
        print(f"{path.name:<16} {path.stat().st_size / 1e6:5.2f} {t_load:14.1f} {t_digest:10.1f} "
              f"{t_digest / t_full:6.1%} {t_full:19.1f}")
    t_model = _median_ms(lambda: load_trained(None, model=args.model), args.repeats)
    print(f"load_trained({args.model!r}): {t_model:.0f} ms")


if __name__ == "__main__":
    main()
