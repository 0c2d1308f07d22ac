"""ColonMapper: topological mapping and Bayesian localization for colonoscopy."""

__version__ = "0.1.0"

from .errors import ColonMapperError, UsageError  # noqa: E402,F401
