"""Turn on float64 in JAX before any array is created.

Safety margins of 1e-6 are meaningless in float32 (the published reference
implementation ran in float32), so importing ``rta_service`` enables x64.
"""

import jax

jax.config.update("jax_enable_x64", True)
