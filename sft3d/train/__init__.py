"""The training stage: the only package that imports torch."""

import os

# OpenMP threads that spin while waiting make torch's CPU kernels (index_add_ above all) 5–10× slower
# as soon as another process wants the same cores (measured: 14 ms → 1.6 ms per sparse-conv offset
# with two busy cores). Passive waiting must be set before torch is first imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
