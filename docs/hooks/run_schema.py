"""What the run-folder reference says about each file, array, pair family and ``metrics.json`` key.

The *names* come from the code wherever the code declares them (:data:`isps_torch.sim.pairs.PAIR_FAMILIES`,
:data:`isps_torch.experiment.report.REGION_KEYS`, :data:`isps_torch.experiment.report.CERTIFIED_SET_KEYS`,
:data:`isps_torch.experiment.stages.tube.CERTIFIED_SET_KEYS`); this file holds only the descriptions. The hook
(``generate.py``) fails the build when a declared name has no description here or a description names nothing
the code declares; ``tests/test_run_folder_docs.py`` runs a small run and fails when it writes a file, an
array or a key that is not described here. Descriptions are Markdown.
"""

from __future__ import annotations

#: Files and folders of a run folder (glob patterns relative to it).
FILES: dict[str, str] = {
    "config.yaml": "the resolved config (every default filled in; the input paths `system.factory`, "
    "`evaluation.plant` and `data.path` absolute, so the folder works from any working directory; the settings "
    "of a skipped stage are kept)",
    "dataset.npz": "the training data actually used: `inputs_<i>` `(N, i·n)` and `targets_<i>` `(N, n)` for each "
    "unknown subsystem `i` (1-based)",
    "model/gp_f<i>.pt": "the fitted GP of subsystem `i`; load with [`DriftGP.load`][isps_torch.DriftGP] "
    "(`torch.load(weights_only=True)`: no code runs on load)",
    "stages/models.json": "the models stage: `kinds` (what each `μ_i` is), `files` (its GP file), `fit_info`, "
    "`roundoff`",
    "stages/bounds.json": "the bounds stage: everything [`BoundsResult`][isps_torch.experiment.stages.BoundsResult] "
    "holds",
    "stages/control.json": "the control stage: the gains, the Lipschitz table, the gain conditions, the input-gain "
    "check",
    "stages/certify.json": "the certify stage: the `certificate` (for a reader; reuse recomputes it), the "
    "`region` and the `certified_set` (each `null` when off)",
    "closeness.npz": "the closeness of every pair over time and both bounds ([below](#closenessnpz)); no pair "
    "columns when the simulation was skipped (`metrics.json` `skipped`)",
    "certified_set.npz": "the certified set by tubes, state by state ([below](#certified_setnpz)); only with "
    "`certify.enabled`",
    "figures/*.png": "the closeness envelope with both bounds, the config's pairs (closeness and states), the "
    "violations; the region and the certified set where computed; `uniform_coverage.png` with "
    "`bounds.uniform.coverage_scan` (only with `output.figures`)",
    "tb/": "TensorBoard event files (`tensorboard --logdir runs`; only with `output.tensorboard`)",
    "run_status.json": "what the process was doing: `running`, `complete` or `failed` (with the error), its pid "
    "and host, start and end times",
    "metrics.json": "the results ([below](#metricsjson)); strict JSON, written last",
}

#: Per stage record ``stages/<stage>.json``: its top-level keys.
STAGE_KEYS: dict[str, dict[str, str]] = {
    "models": {
        "kinds": "per subsystem: `known`, `exact`, `zero` or the GP kind",
        "files": "per subsystem: the GP file (relative), `null` without one",
        "fit_info": "the fit's report per subsystem (as `metrics.json` `gp_fit`)",
        "roundoff": "the float64 round-off of each `μ_i` (as `gp_mean_roundoff`)",
    },
    "bounds": {
        "rho_bar": "per subsystem: `‖ρ̄_i‖` and where the maximum was found (`null` where `f_i` is known)",
        "rho_norm": "the norm used over the outputs",
        "error_bounds": "per subsystem the model-error bound `ē_i` used",
        "mc": "the Monte Carlo result (as `mc_probability`)",
        "probability_lower": "the probability the certificate holds with",
        "probability_source": "where that probability comes from, in words",
        "extra": "the optional bounds (`deterministic`, `rkhs`) and `uniform_bounds`, as they appear in `metrics.json`",
        "roundoff_notes": "where the GP round-off reaches 1 % of a bound",
        "negative_variances_clamped": "clamped posterior variances",
        "origin": "how the error bounds came about: `exact`, `none`, `config` (`bounds.error_bound`), "
        "`monte_carlo_inverse` (`bounds.target_probability`), `uniform` (`bounds.uniform`) or "
        "`uniform_fitted_kernel` (its sub-Gaussian method with hyperparameters fitted on the same data); the "
        "provenance's `error_bound` label follows it",
    },
    "control": {
        "gains": "`λ_1..λ_h`",
        "lipschitz": "the `L_{ψ_j ξ_k}` table and its estimate (as `metrics.json` `lipschitz`)",
        "gain_conditions_ok": "whether every strict gain condition holds",
        "input_gain": "the input-gain check (as `metrics.json` `input_gain`)",
    },
    "certify": {
        "certificate": "the certificate: `k_i`, `k`, `c̃`, both `c`, the bounds it used",
        "region": "the certified region (as `metrics.json` `region_detail`), `null` when off",
        "certified_set": "the certified sets (rebuilt by `load_run`), `null` when off",
        "coverage_scan": "the rows of `metrics.json` `uniform_coverage` (`[]` without `bounds.uniform.coverage_scan`)",
    },
}

#: ``closeness.npz``: ``{array: (shape, what)}``.
CLOSENESS_NPZ: dict[str, tuple[str, str]] = {
    "t": ("(T,)", "the saved time grid (every `sim.save_every` steps; always includes `0` and `t_final`)"),
    "closeness": ("(T, pairs)", "`d(t) = ‖φ(ξ(t)) − φ(ξ′(t))‖`; the config's `initial_states` pairs first, then "
                  "the sampled pairs; NaN after a trajectory became non-finite"),
    "bound_paper": ("(T, pairs)", "the paper's printed bound for each pair ([Theory](../theory.md#the-two-errors-in-the-final-bound)); `inf` without a certificate"),
    "bound_corrected": ("(T, pairs)", "the corrected bound for each pair; `inf` without a certificate"),
    "family": ("(pairs,)", "the pair's family ([Pair families](#pair-families))"),
    "status": ("(pairs,)", "the pair's status (the worse of its two trajectories)"),
    "d0": ("(pairs,)", "the initial closeness"),
    "dv_inf": ("(pairs,)", "`‖υ̂ − υ̂′‖∞` over the horizon"),
    "exit_step": ("(pairs,)", "the step at which the pair left `X` (`-1`: never)"),
    "nonfinite_step": ("(pairs,)", "the step at which the pair became non-finite (`-1`: never)"),
    "exceeds_paper": ("(pairs,)", "whether the pair's closeness exceeds the paper's bound at some time"),
    "exceeds_corrected": ("(pairs,)", "whether it exceeds the corrected bound at some time"),
}  # fmt: skip

#: ``certified_set.npz`` (the names: :data:`isps_torch.experiment.stages.tube.CERTIFIED_SET_KEYS`).
CERTIFIED_SET_NPZ: dict[str, tuple[str, str]] = {
    "states": ("(S, d)", "the uniform states of `X` certified one by one (the reference states first)"),
    "certified": ("(S,)", "whether the state's tube certifies it"),
    "stayed": ("(S,)", "whether its simulated trajectory stayed in `X` (false beyond the reference states)"),
    "margin": ("(S,)", "the smallest distance of the tube to the boundary of `X`"),
    "terminal_time": ("(S,)", "when the tube enters the terminal ball (`inf` where not certified)"),
    "reason": ("(S,)", "`certified`, or why not (the reasons of [`StateCertificate`][isps_torch.StateCertificate])"),
    "steps": ("(S,)", "the adaptive steps the tube took"),
    "in_ball": ("(S,)", "whether the state lies in the certified ball region"),
    "reference_states": ("()", "how many leading states were simulated (the reference)"),
    "tube_t": ("(T_s,)", "times of the recorded reference trajectories (`figures/tubes.png`)"),
    "tube_states": ("(T_s, K, d)", "those trajectories"),
    "tube_index": ("(K,)", "their indices into `states`"),
}  # fmt: skip

#: Pair families (the names: :data:`isps_torch.sim.pairs.PAIR_FAMILIES`).
FAMILIES: dict[str, str] = {
    "config": "the config's `sim.initial_states` pairs (always first)",
    "uniform": "both states uniform in `X`",
    "near": "a uniform state and a small perturbation of it",
    "input": "one uniform state, two inputs `υ̂ ≠ υ̂′` (input-perturbed)",
    "region": "both states uniform in the certified ball region `R` (needs `region.enabled`)",
    "region_near": "a state of `R` and a nearby one in `R`",
    "region_input": "one state of `R`, two inputs within the region's `Δ`",
    "certified": "both states drawn from the certified set by tubes (needs `certify.enabled`)",
    "certified_near": "a certified state and a nearby certified one",
    "certified_input": "one certified state of the input-perturbed set, two inputs",
}

#: Top-level keys of ``metrics.json`` (in the order they are written).
METRICS: dict[str, str] = {
    "system": "the system's name",
    "h": "the number of subsystems",
    "n": "the size of each block (`ξ_i ∈ ℝⁿ`)",
    "model": "`gp`, `exact` or `zero`",
    "gains": "`λ_1..λ_h`",
    "gain_conditions_ok": "whether all strict gain conditions of Theorem 4.1 hold",
    "gain_conditions": "each condition's threshold and margin",
    "input_gain": "whether `G` is invertible on `X` ([below](#input_gain))",
    "theorem_conditions_ok": "the gain conditions hold *and* `G` is invertible (the summary's \"theorem's "
    'conditions hold / FAIL")',
    "k": "the decay rate `k = min k_i`",
    "k_i": "the stage rates",
    "c_tilde": "`c̃`",
    "c_paper": "`3c̃/(ek)` (the paper's)",
    "c_corrected": "`c = √(c̃/k)` (corrected)",
    "certified": "whether `k > 0`, i.e. a certificate exists",
    "probability_source": "which probability the certificate holds with (Remark 4.3), in words",
    "lipschitz": "the table `L[j−1][k−1]` of `L_{ψ_j ξ_k}` used (proven with `controller.lipschitz.method: "
    "proven`, else the estimate with its margin), the raw and sampled values beside it, where they were found, the "
    "settings; for a proven table also `method`, `boxes`, `exhausted`, per-row `provenance` and its `seconds`",
    "rho_bar": "`‖ρ̄_i‖` per subsystem",
    "rho_bar_detail": "per output values and where the maximum was found",
    "gp_mean_roundoff": "the float64 round-off of each `μ_i`",
    "gp_roundoff_warnings": "where that round-off reaches 1 % of the error bound",
    "negative_variances_clamped": "clamped posterior variances",
    "error_bound": "the model-error bound `ē_i = ‖η_i‖‖ρ̄_i‖` used, per subsystem",
    "mc_probability": "`lower`, `upper` (the Clopper–Pearson interval), `confidence`, `samples`, `successes`, `max_error` (the largest `‖f_i − μ_i‖` over the samples), "
    "`grid`, `how`; without a Monte Carlo run, `samples` 0 and a `note` (`lower`, `upper` `null` where it was "
    "skipped: no true drifts)",
    "deterministic": "the bound of Lemma 3.5, when `bounds.deterministic` is configured",
    "rkhs": "the bound of Lemma 3.2, when `bounds.rkhs` is configured",
    "uniform_bounds": "the model-error bounds from the data alone, when `bounds.uniform` is configured "
    "([below](#uniform_bounds))",
    "pairs": "the number of pairs",
    "config_pairs": "for each of the config's pairs: the states, statuses, exit/non-finite steps and times, "
    "`d0`, final closeness, whether it exceeds each bound",
    "final_closeness_max": "the largest final closeness over the `ok` pairs",
    "final_closeness_median": "the median final closeness over the `ok` pairs",
    "violations": "pairs whose closeness exceeds a bound ([below](#violations))",
    "status_counts": "`ok`, `left_box`, `non_finite`",
    "v_hat_time_varying": "whether `sim.v_hat` varies in time (then the bounds use `Δ`, the input's variation)",
    "gp_fit": "per subsystem: the hyperparameters, the marginal log likelihood, each restart's status",
    "region": "the certified invariant region ([below](#region)), `null` unless `region.enabled`",
    "region_detail": "everything the region holds ([below](#region_detail)), `null` unless `region.enabled`",
    "certified_set": "the certified set by tubes ([below](#certified_set)); only with `certify.enabled`",
    "certified_set_detail": "its constants and settings ([below](#certified_set_detail)); only with "
    "`certify.enabled`",
    "uniform_coverage": "with `bounds.uniform.coverage_scan`: one row per `B / ‖μ‖_k`, the tubes certified "
    "again with that `B`'s bounds ([below](#uniform_coverage))",
    "data_design": "the design of a designed data source (`grid`, `sobol`, `greedy_variance`)",
    "provenance": "where each constant of the certificate comes from: `proven`, `estimated` or `assumed` "
    "([below](#provenance))",
    "skipped": "the stages a run without true drifts skipped, each with why: `monte_carlo`, `simulation` "
    "(`sim.*`), `stay_set` (`certify.reference_states`); `{}` when none was",
    "parent": "the run that a run made by `isps-torch simulate` reuses (its folder and metrics)",
    "seed": "the run's seed",
    "device": "the torch device",
    "config_path": "the config file the run came from",
    "timings_s": "wall time of each stage and the total",
    "integrity": "the SHA-256 of every record ([below](#integrity))",
}

#: The sub-keys of some ``metrics.json`` blocks (a test checks them against a small run).
BLOCKS: dict[str, dict[str, str]] = {
    "input_gain": {
        "invertible": "whether `G` is invertible at every sampled state and `det G` keeps its sign",
        "min_singular_value": "the smallest singular value of `G` over the states sampled inside `X`",
        "argmin": "where it was found",
        "samples": "how many states were sampled",
        "sign_change": "whether `det G` changes sign between them (then `G` is singular in between)",
        "why": "why `G` is not invertible, in words (`null` when it is)",
    },
    "violations": {
        "paper": "pairs whose closeness exceeds the paper's bound at some time (over finite pairs)",
        "corrected": "the same for the corrected bound",
        "pairs_counted": "how many pairs these counts are over",
        "counted_over": "which pairs, in words",
        "paper_in_box": "`paper` over the pairs that stayed in `X`",
        "corrected_in_box": "`corrected` over the pairs that stayed in `X`",
        "pairs_in_box": "how many pairs stayed in `X`",
        "pairs_excluded": "pairs not counted",
        "excluded_because": "why, in words",
        "phi_nonfinite_pairs": "pairs whose `φ` became non-finite",
        "by_family": "per [pair family](#pair-families): `pairs`, `ok` and the violation counts",
    },
    "integrity": {
        "algorithm": "`sha256`",
        "files": "relative path → SHA-256 of each record",
        "inputs": "`system.factory` and `evaluation.plant`: each its `path` and `sha256`",
    },
    "provenance": {
        "error_bound": "the model-error bounds `ē_i`: `assumed` when the user gave them (`bounds.error_bound`, "
        "with or without a Monte Carlo probability; also `model: exact`, the given drifts taken as the truth), "
        "`estimated` from the Monte Carlo inverse (`bounds.target_probability`), `proven` from the data alone "
        "(`bounds.uniform`, given its assumptions; a relative `B` counts, recorded as data-dependent) or with "
        "nothing unknown",
        "rho_bar": "`ρ̄_i`: `estimated` (a sampled search for the largest posterior std), `proven` (the branch "
        "and bound of `bounds.uniform`); `null` without a GP",
        "lipschitz": "the `L_{ψ_j ξ_k}` table: `proven` when the proven table was used (every row; "
        "`controller.lipschitz.method: proven`), else `estimated` (sampled, with a margin); `null` when `h = 1`",
        "L_phi": "the regions' `L_φ` (the run's and the certified set's terminal ball): `proven` when proven by "
        "branch and bound, else `estimated`; `null` without a region",
        "tube_roundoff": "the tubes' round-off allowance, bounded from the computation: `proven` when every part "
        "is derived (`h = 1`, or the virtual controls' float error bounded on `X`: GP-mean, zero, constant or "
        "known drift models built from the elementary `torch` operations the analysis covers), else `estimated` (the float error of `φ` and `φ⁻¹` measured at sample points); `null` "
        "without a certified set",
        "assumptions": "what the labels rest on: `model`, `true_drifts` (whether a true drift entered a bound), "
        "`kernel` and `noise` of the GPs, the user's `error_bound`, the `monte_carlo` settings, the tubes' "
        "`tube_roundoff` bound (its parts, `rtol`, `allowance`, `status`, the proven `evaluation_blocks` and "
        "the `evaluation_measured` cross-check), `libm` (the 16-ulp allowance of the "
        "maths library, where a proof uses it), and with `bounds.uniform` its `uniform` assumptions: `method`, "
        "`kernel` (which kernel `B` refers to), `rkhs_norm` (`B` per subsystem and output), `rkhs_norm_choice`, "
        "`noise_model`, `delta` (each where it applies)",
        "summary": "one line: `proven, given: …` when every constant used is proven; else which results (the "
        "certificate, the region, the certified set) are proven given what, and what is estimated and assumed "
        "(also printed by the run)",
    },
}

#: ``metrics.json["uniform_bounds"]`` (``bounds.uniform``; ``docs/theory.md``, model-error bounds from data alone).
UNIFORM_BOUNDS: dict[str, str] = {
    "method": "`energy` or `subgaussian`",
    "delta": "the total failure probability",
    "noise": "the noise model: one of `bound`, `gaussian_std`, `energy`, `subgaussian` with its value",
    "noise_events": "how many noise events `delta` is split over (one per output of each learned subsystem)",
    "rkhs_norm": "`bounds.uniform.rkhs_norm` as given (`{relative: c}` or `{absolute: …}`)",
    "data_dependent": "whether `B` was chosen from the data (`relative`)",
    "kernel": "the kernel `B` refers to",
    "regularization_choice": "which `λ` the bounds use: the posterior's own noise variance plus jitter",
    "polynomial_drifts": "the unknown drifts known to be polynomials (a pure SE kernel holds none: warned)",
    "polynomial_drift_warning": "the subsystems warned: a polynomial drift met a pure SE kernel (`gp.kernel: se`), so "
    "no `B` holds for it, or an SE + polynomial kernel whose fitted `σ_p` is at its floor (its norm there is about "
    "its coefficients over `σ_p`, far above a `B` from `‖μ‖_k`)",
    "per_subsystem": "per learned subsystem `\"i\"` (1-based) the keys below",
}

#: ``metrics.json["uniform_bounds"]["per_subsystem"]["i"]``.
UNIFORM_SUBSYSTEM: dict[str, str] = {
    "error_bound": "`ē_i = ‖(η_j σ̄_j)_j‖₂`, the bound the certificate, the region and the tubes use",
    "error_bound_per_output": "`η_j σ̄_j` per output",
    "eta": "`η_j` (energy) or `β_j` (sub-Gaussian)",
    "rkhs_norm": "`B_j`",
    "mu_norm": "`‖μ_j‖_k` of the fitted posterior",
    "min_consistent_rkhs_norm": "the smallest `B` the data and the noise model allow",
    "regularization": "`λ_j` of the bound",
    "noise_energy": "`Γ_j²`, the bound of the noise energy",
    "sigma_bar": "the proven sup of the posterior std (the paper's `ρ̄`): `lower`, `upper` (one per output), "
    "`boxes`, `seconds`, `converged` (false: a budget was spent, the upper bound is still proven)",
    "sigma_bar_regularized": "the same at the bound's `λ_j`, only where it differs from the fitted noise variance",
}

#: A row of ``metrics.json["uniform_coverage"]``.
UNIFORM_COVERAGE: dict[str, str] = {
    "relative": "`c = B / ‖μ‖_k`",
    "rkhs_norm": "`B` per subsystem and output",
    "error_bound": "`ē_i` at that `B` (at the run's `λ` and `σ̄`)",
    "falsified": "the outputs whose `B` the data falsify (then the other entries are `null`)",
    "certified": "how many of the run's `certify.states` the tubes certify",
    "states": "`certify.states`",
    "volume_fraction": "the Clopper–Pearson interval of the certified fraction of `X`",
    "coverage": "that of the run's stay-set that is certified (`null` without a stay-set)",
    "certified_but_left": "certified reference states that left `X` (0, if sound)",
    "ball_radius": "the radius of the ball region the tubes end in (`null`: none)",
    "along_tubes": "how many states the map along the tubes certified at that `B` (`null` without a map: "
    "`certify.local_bounds.along_tubes`, or no terminal ball)",
    "ball_error_bounds": "the ball's bounds over its enclosure at that `B` (`null` where the ball keeps the "
    "bounds over `X`)",
}

#: ``metrics.json["region"]`` (the names: :data:`isps_torch.experiment.report.REGION_KEYS`).
REGION: dict[str, str] = {
    "certified": "whether a region exists",
    "why_none": "why not, in words (`null` when it does)",
    "zeta_star": "the equilibrium `ζ* = -A⁻¹Eυ̂` of the nominal `ζ` dynamics",
    "x_star": "`x* = φ⁻¹(ζ*)` (see [Choosing X and υ̂](../how-to.md#choosing-x-and-the-input))",
    "k_a": "the decay rate of the absolute (one-trajectory) bound",
    "W": "the weight of that bound",
    "r_inf": "the smallest radius the bound allows (`r_∞`)",
    "r_X_bound": "a lower bound on the distance from `ζ*` to the image of `∂X`",
    "r_X_sampled": "the sampled distance (an upper estimate)",
    "radius": "the radius `r` used",
    "volume_fraction": "the Clopper–Pearson interval of the fraction of `X` that `R` covers",
    "G_min_singular_value": "the smallest singular value of `G` on `R`",
    "pairs": "the region pairs simulated",
    "exits": "region pairs that left `X` (none, if sound)",
    "nonfinite": "region pairs that became non-finite",
    "absolute_violations": "trajectories above the absolute bound",
    "corrected_violations": "region pairs above the corrected bound",
}

#: ``metrics.json["region_detail"]`` (the region's whole record).
REGION_DETAIL: dict[str, str] = {
    **{k: REGION[k] for k in ("certified", "why_none", "zeta_star", "x_star", "k_a", "W", "r_inf", "r_X_bound",
                              "r_X_sampled", "radius", "volume_fraction", "G_min_singular_value")},
    "v_hat": "`υ̂_0`, the constant input (or the mean of a time-varying one)",
    "input_deviation": "`Δ`, the largest `‖υ̂(t) − υ̂_0‖` the region allows",
    "W_i": "the per-stage weights",
    "r_X_argmin": "where the sampled distance was found",
    "L_phi": "a Lipschitz constant of `φ` used (proven where `L_phi_method` is `proven`)",
    "L_phi_sampled": "the largest `‖Dφ‖₂` sampled, a lower bound of `sup_X ‖Dφ‖₂` (beside `L_phi`)",
    "L_phi_method": "`proven`, `sampled`, or `sampled (why)` where a proof was asked for and is impossible",
    "grid_evaluations": "the grid search's controller evaluations",
    "radius_basis": "which radius bound was used",
    "radius_fraction": "`region.radius_fraction`",
    "volume_samples": "the samples of the volume fraction",
    "volume_confidence": "its confidence",
    "lower": "the box `X`, lower corner",
    "upper": "the box `X`, upper corner",
    "error_bounds": "the model-error bounds `ē_i` it used",
    "error_bounds_scope": "where they hold: `X`, or `ball` (proven on `enclosure`, a box enclosing the ball: "
    "`certify.local_bounds`, [Theory: local model-error bounds](../theory.md#local-model-error-bounds))",
    "enclosure": "that box's lower and upper corners (`null` for `X`)",
    "lipschitz": "the Lipschitz table it used",
    "absolute_max_ratio": "the largest `‖ζ − ζ*‖ / bound` over the region pairs",
}  # fmt: skip

#: ``metrics.json["certified_set"]`` (the names: :data:`isps_torch.experiment.report.CERTIFIED_SET_KEYS`).
CERTIFIED_SET: dict[str, str] = {
    "method": "`tube`",
    "states": "how many uniform states of `X` were certified one by one (`certify.states`)",
    "certified": "how many of them are certified",
    "volume_fraction": "the Clopper–Pearson interval of the certified fraction of `X`",
    "reference_states": "how many leading states were simulated (`certify.reference_states`)",
    "stayed": "how many of those stayed in `X`",
    "stay_fraction": "the interval of the fraction that stayed",
    "coverage": "the interval of the fraction of the staying states that are certified",
    "certified_but_left": "certified reference states that left `X` (0, if sound)",
    "ball_volume_fraction": "the interval of the fraction in the certified ball region",
    "terminal_time_median": "the median time at which a certified tube enters the terminal ball",
    "seconds": "the certification's wall time",
    "stay_seconds": "the reference simulation's wall time",
    "pairs": "the `certified*` pairs simulated",
    "exits": "those that left `X` (none, if sound)",
    "nonfinite": "those that became non-finite",
    "absolute_violations": "trajectories above their tube plus the simulation's numerical allowance",
    "absolute_allowance": "the largest numerical allowance added to a tube over these pairs: twice the gap "
    "between the simulation's RK4 and the exact solution `e^{At}` on the nominal (`null` without pairs)",
    "corrected_violations": "pairs above the corrected bound",
}

#: ``metrics.json["certified_set_detail"]``.
CERTIFIED_SET_DETAIL: dict[str, str] = {
    "method": "`tube`",
    "lower": "the box `X`, lower corner",
    "upper": "the box `X`, upper corner",
    "settings": "the [`TubeSettings`][isps_torch.TubeSettings]",
    "block_tube": "whether the per-block comparison tube was used",
    "v_hat": "`υ̂_0`",
    "input_deviation": "`Δ`",
    "zeta_star": "`ζ*`",
    "error_bounds": "the model-error bounds the tubes use (`certify.error_bound`: by default the largest "
    "`‖f_i − μ_i‖` over the Monte Carlo states times `1 + certify.error_margin`, at least the certificate's `ē_i`)",
    "W_i": "the per-stage weights",
    "omega": "`ω = ‖(W_1, …, W_{h−1}, W_h + Δ)‖`, the norm of the tube's block forcing",
    "lambda_min": "`λ_min = min λ_i`, the decay rate of the norm tube",
    "tube_limit": "the largest tube radius allowed",
    "radius": "the radius `r` of the certified ball region the tubes end in (the terminal ball)",
    "max_step": "the largest adaptive step",
    "levels": "the dyadic refinement levels",
    "min_step": "the smallest step",
    "max_steps": "the step budget per state",
    "rtol": "the relative tolerance",
    "why_none": "why nothing can be certified, in words (`null` otherwise)",
    "reasons": "per reason (certified, or why not): how many states",
    "steps_median": "the median steps of a certified state",
    "steps_max": "the most steps of any state",
    "ball_not_certified": "states in the ball region that the tubes do not certify",
    "input_set": "the input-perturbed set (`input_deviation`, `tube_limit`, `why_none`), `null` without one",
    "local_boxes": "the ladder's boxes `x* + s (X − x*)` (`certify.local_bounds.scales`) with their own bounds "
    "(`lower`, `upper`, `error_bounds`, `scale`), tried on the states the bounds over `X` leave",
    "local_bounds": "`null` without `certify.local_bounds` and `bounds.uniform`; else `ball` (its bounds over its "
    "`enclosure`, `used`, `why_not`), `boxes` (each box's bounds and proven `sigma_bar`), `error_map` (per learned "
    "subsystem the map's `shape`, each output's proven `sigma` map summary, the cells' `median` and `max` bound and "
    "the bound over `X`; `null` without `certify.local_bounds.along_tubes` or a terminal ball) and `certified_by` "
    "(how many states each bound certified: `X`, `s=<scale>`, `along_tubes`)",
    "error_map": "the map of the bounds along the tubes (`certify.local_bounds.along_tubes`): per learned subsystem "
    "(1-based keys) its grid `shape` and the `min`, `median`, `max` of its cells' bounds; `null` without one. The "
    "cells themselves are in the set's record, `stages/certify.json`",
    "roundoff": "the tube check's round-off bound (`TubeRoundoff`: its parts, `allowance`, `atol`, `status`, "
    "`evaluation_blocks`, `evaluation_measured`); a set rebuilt from this record reuses it",
    "absolute_max_ratio": "the largest tube ratio over the `certified*` pairs",
}
