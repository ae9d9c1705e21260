"""python scripts/sklearn_gmm.py DATA.npy --n-components 8 --covariance-type full --n-init 1 --reg-covar 1e-6 --tol 1e-3 --max-iter 100 --seed 0

Reference fit with scikit-learn's GaussianMixture for the facefit sampler's EM (tests
and benchmarks compare against it). Reads a float64 [N, D] .npy file and prints one JSON
object on stdout:
  mean_log_likelihood    gm.score(X), nats per sample
  lower_bound            gm.lower_bound_
  n_iter, converged      of the kept restart
  fit_seconds            wall time of gm.fit (all restarts, k-means initialisation included)
  seconds_per_iteration  mean wall time of one E-step + M-step, timed on the fitted model
  sklearn_version, numpy_version, n_samples, dim
"""

import argparse
import json
import sys
import time


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", help="float64 .npy file of shape [N, D]")
    parser.add_argument("--n-components", type=int, required=True)
    parser.add_argument("--covariance-type", choices=["full", "diag"], default="full")
    parser.add_argument("--n-init", type=int, default=1)
    parser.add_argument("--reg-covar", type=float, default=1e-6)
    parser.add_argument("--tol", type=float, default=1e-3)
    parser.add_argument("--max-iter", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--timing-iterations",
        type=int,
        default=3,
        help="E+M steps timed after the fit for seconds_per_iteration (0: skip)",
    )
    return parser.parse_args(argv)


def main(argv):
    args = parse_args(argv)
    import numpy as np
    import sklearn
    from sklearn.mixture import GaussianMixture

    x = np.load(args.data).astype(np.float64, copy=False)
    gm = GaussianMixture(
        n_components=args.n_components,
        covariance_type=args.covariance_type,
        n_init=args.n_init,
        reg_covar=args.reg_covar,
        tol=args.tol,
        max_iter=args.max_iter,
        random_state=args.seed,
    )
    t0 = time.perf_counter()
    gm.fit(x)
    fit_seconds = time.perf_counter() - t0
    result = {
        "mean_log_likelihood": float(gm.score(x)),
        "lower_bound": float(gm.lower_bound_),
        "n_iter": int(gm.n_iter_),
        "converged": bool(gm.converged_),
        "fit_seconds": fit_seconds,
        "seconds_per_iteration": None,
        "sklearn_version": sklearn.__version__,
        "numpy_version": np.__version__,
        "n_samples": int(x.shape[0]),
        "dim": int(x.shape[1]),
    }
    if args.timing_iterations > 0:
        # The same two calls GaussianMixture.fit makes per EM iteration.
        t0 = time.perf_counter()
        for _ in range(args.timing_iterations):
            _, log_resp = gm._e_step(x)
            gm._m_step(x, log_resp)
        result["seconds_per_iteration"] = (time.perf_counter() - t0) / args.timing_iterations
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main(sys.argv[1:])
