"""The numbers the paper reports (VLN on the Fly, Tables I-V), as printed.

They stand beside the simulated tables. Units as in the paper: centimetres for errors, metres
for jitter, shares in [0, 1] (percentages divided by 100).
"""

from __future__ import annotations

# Table I: open-vocabulary object-goal navigation, 5 flights per referent.
TABLE_I = {
    "flights_per_referent": 5,
    "rows": {
        "trash bin": {"success_rate": 1.00, "goal_error_cm": 0.00, "tracking_error_cm": 34.96,
                      "gpu_percent": 42.2},
        "chair": {"success_rate": 0.80, "goal_error_cm": 10.07, "tracking_error_cm": 26.13,
                  "gpu_percent": 37.3},
        "fire extinguisher": {"success_rate": 0.80, "goal_error_cm": 7.08,
                              "tracking_error_cm": 37.64, "gpu_percent": 38.4},
    },
    "overall": {"success_rate": 0.87, "goal_error_cm": 5.72, "tracking_error_cm": 32.91,
                "gpu_percent": 39.3},
}  # fmt: skip

# Table II: onboard VLM inference timing (N = 1865 queries, Jetson Orin NX) [s].
TABLE_II = {
    "queries": 1865,
    "time_to_first_token_s": {"median": 0.60, "p95": 0.66, "max": 0.72},
    "total_s": {"median": 0.79, "p95": 0.88, "max": 1.12},
}

# Table III: grounding-resolution ablation on replayed onboard depth frames.
TABLE_III = {
    "1x1": {"valid_goal_rate": 0.94, "jitter_m": 0.07},
    "3x3": {"valid_goal_rate": 1.00, "jitter_m": 0.70},
    "5x5": {"valid_goal_rate": 1.00, "jitter_m": 1.27},
    "pixel": {"valid_goal_rate": 0.15, "jitter_m": 1.16},
}

# Table IV: VLM region selection by prompted referent (N = 1865 replayed queries).
TABLE_IV = {
    "chair": {"placement": "left", "not_visible": 0.53, "modal_region": "top-left",
              "share": 0.86},
    "trash bin": {"placement": "center", "not_visible": 0.44, "modal_region": "center",
                  "share": 0.90},
    "fire extinguisher": {"placement": "absent", "not_visible": 0.66,
                          "modal_region": "center", "share": 0.79},
}  # fmt: skip

# Table V: cluttered flights toward the trash bin (n = 6: 4 executed, 2 safe no-commits).
TABLE_V = {
    "flights": 6,
    "executed": 4,
    "safe_no_commits": 2,
    "collisions": 0,
    "runs": [
        {"goal_error_cm": 0.00, "tracking_mean_cm": 14.5, "tracking_p90_cm": 18.6},
        {"goal_error_cm": 18.3, "tracking_mean_cm": 15.1, "tracking_p90_cm": 26.4},
        {"goal_error_cm": 20.7, "tracking_mean_cm": 29.9, "tracking_p90_cm": 79.1},
        {"goal_error_cm": 0.00, "tracking_mean_cm": 10.9, "tracking_p90_cm": 21.2},
    ],
    "mean": {"goal_error_cm": 9.75, "tracking_mean_cm": 17.6, "tracking_p90_cm": 36.3},
}
