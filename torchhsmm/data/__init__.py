"""Demonstrations: the :class:`Demos` container, the ``.npz`` format and the pbdlib recordings.

Task generators (synthetic dressing, shoe, ...) are not part of the library: they live with the
experiments, in ``experiments/tasks/``.
"""

from .demos import DEFAULT_DT, Demo, Demos, stack_demos, validate_demos
from .npz import load_demos_npz, save_demos_npz
from .pbdlib import PBDLIB_ENV_VAR, PbdlibTPDemos, load_pbdlib_test_wait, load_pbdlib_tp_hmm_reg, pbdlib_data_dir

__all__ = [
    "DEFAULT_DT",
    "PBDLIB_ENV_VAR",
    "Demo",
    "Demos",
    "PbdlibTPDemos",
    "load_demos_npz",
    "load_pbdlib_test_wait",
    "load_pbdlib_tp_hmm_reg",
    "pbdlib_data_dir",
    "save_demos_npz",
    "stack_demos",
    "validate_demos",
]
