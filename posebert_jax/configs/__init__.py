"""Config presets as code: each module's `get_config()` returns a full `Config`.

Run one with `posebert-jax train --config NAME --workdir DIR [--set key=value ...]`.
"""
