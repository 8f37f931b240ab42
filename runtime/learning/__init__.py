"""Learning: the laws (``laws``), their lifted operators (``lifted``), the guard on every
plan (``guard``) and the check of the learning map before anything moves (``convergence``).

The public names are those of ``runtime.learning.laws``.
"""

from runtime.learning.laws import EDGE_PERIODS as EDGE_PERIODS  # noqa: F401
from runtime.learning.laws import FILTER_ORDER as FILTER_ORDER
from runtime.learning.laws import LAWS as LAWS
from runtime.learning.laws import PAPERS_LAW as PAPERS_LAW
from runtime.learning.laws import Learner as Learner
from runtime.learning.laws import RecordNotLearnable as RecordNotLearnable
from runtime.learning.laws import hold_modes as hold_modes
from runtime.learning.laws import lead as lead
from runtime.learning.laws import learned_state as learned_state
from runtime.learning.laws import mac_input as mac_input
from runtime.learning.laws import make_learner as make_learner
from runtime.learning.laws import state_error as state_error
from runtime.learning.laws import time_derivative as time_derivative
from runtime.learning.laws import zero_phase_lowpass as zero_phase_lowpass
