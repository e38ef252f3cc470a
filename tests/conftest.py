"""Tests run in float64 (x64 on); float32 behaviour is tested explicitly where it matters."""



import jax

jax.config.update("jax_enable_x64", True)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile(
    "diffcam", deadline=None, max_examples=25, derandomize=True, print_blob=True
)
hypothesis.settings.load_profile("diffcam")
