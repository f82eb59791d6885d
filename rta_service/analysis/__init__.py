"""Analyses of filters: the validity check (``rta.check``) and the differentiable safe command.

- :mod:`~rta_service.analysis.check`: :func:`check`, the counterexample search (report, verdict, exit status);
  its targets in :mod:`~rta_service.analysis.targets`, the search in :mod:`~rta_service.analysis.search`,
  default regions per scenario in :mod:`~rta_service.analysis.regions`, the figure in
  :mod:`~rta_service.analysis.figure`, the command in :mod:`~rta_service.analysis.cli` (docs/check.md);
- :mod:`~rta_service.analysis.differentiable`: :func:`safe_command` (docs/differentiable.md).
"""

from rta_service.analysis.check import CheckReport, Counterexample, check
from rta_service.analysis.differentiable import safe_command, safe_command_and_info

__all__ = ["CheckReport", "Counterexample", "check", "safe_command", "safe_command_and_info"]
