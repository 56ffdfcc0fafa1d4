"""The thesis's published attitude figures the comparison is scored against (THESIS.md section 3,
tables 3.2 / 3.3). Data only, no imports: the report and the tuner share them."""

# Printed in the thesis's column order pitch, roll, yaw; stored here by axis name.
THESIS_ATTITUDE_RMSE_DEG = {
    "thesis": {
        "dcm": {"pitch": 0.857, "roll": 1.899, "yaw": 2.541},
        "madgwick": {"pitch": 1.552, "roll": 2.811, "yaw": 3.906},
        "suh": {"pitch": 0.832, "roll": 1.816, "yaw": 3.413},
        "ferrarese": {"pitch": 0.906, "roll": 1.158, "yaw": 2.338},
    },
    "thesis-bias10": {
        "dcm": {"pitch": 1.843, "roll": 2.398, "yaw": 4.929},
        "madgwick": {"pitch": 1.605, "roll": 2.910, "yaw": 3.170},
        "suh": {"pitch": 1.357, "roll": 2.187, "yaw": 3.761},
        "ferrarese": {"pitch": 0.938, "roll": 1.152, "yaw": 2.397},
    },
}

__all__ = ["THESIS_ATTITUDE_RMSE_DEG"]
