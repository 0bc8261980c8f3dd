"""The error a configuration that cannot run raises (re-exported by ``cuer_jax.config``)."""


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the key and the fix."""
