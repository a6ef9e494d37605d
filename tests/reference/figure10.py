"""Windows on the deposit of the paper's Figure 10, top row, shared by the model tests."""

import numpy as np

# Figure 10 top row (glass-steel, Pe = 189, Lambda = 0.21).  The windows are centred on
# the independent oracle (tests/reference/model_reference.py, Richardson-extrapolated,
# error < 3e-5): minimum c = 0.3199 at x = 0.6635, c(0.8) = 0.6478, c(0.9) = 0.9791 --
# the paper's figure shows the minimum ~0.3 near x ~ 0.65.  Measured with model.solve:
#   Pe x 2 (D halved): x_min 0.716, c_min 0.306, c(0.9) 0.999     Pe / 2: x_min 0.593
#   Pe x 1.2: c(0.9) 0.989    Pe / 1.2: c(0.9) 0.966
#   Lambda x 1.3: c_min 0.274, c(0.8) 0.878    Lambda / 1.3: c_min 0.359, c(0.8) 0.528
#   Lambda x 1.1: c_min 0.304, c(0.8) 0.724    Lambda / 1.1: c_min 0.335, c(0.8) 0.589
# so each of these fails at least one window, while the solver's own error (2e-3 spec,
# 1.3e-3 measured) leaves a margin of >= 4x inside them.
FIG10_XMIN = (0.645, 0.685)
FIG10_CMIN = (0.310, 0.330)
FIG10_C08 = (0.62, 0.68)
FIG10_C09 = (0.970, 0.988)


def fig10_windows(x, c):
    """Which Figure 10 (top) windows a deposit profile (x, c) meets."""
    i = int(np.argmin(c))
    c08, c09 = np.interp([0.8, 0.9], x, c)
    return {"x_min": FIG10_XMIN[0] < x[i] < FIG10_XMIN[1],
            "c_min": FIG10_CMIN[0] < c[i] < FIG10_CMIN[1],
            "c(0.8)": FIG10_C08[0] < c08 < FIG10_C08[1],
            "c(0.9)": FIG10_C09[0] < c09 < FIG10_C09[1]}
