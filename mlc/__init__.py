"""360-MLC: label-free adaptation of 360-degree room-layout models with multi-view layout consistency.

``mlc`` is a plain library (numpy and torch, no orchestration): geometry and conventions,
multi-view pseudo-labels, the WBC loss and the H_MLC score. The Prefect pipeline lives in
``flows/``.
"""

__version__ = "0.1.0"
