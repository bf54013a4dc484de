"""Trials: scenario presets, the lock-step runner, records, metrics, identification.

Example:
    >>> from encbilat.trial import TrialConfig, run_trial
    >>> result = run_trial(TrialConfig(scenario="free-motion", duration_s=1.0, f_model="true"))
    >>> result.record.columns[:3]
    ['t', 'theta_l_yaw', 'theta_f_yaw']
"""

from encbilat.link.peer import StepTransport as StepTransport
from encbilat.link.peer import memory_pair as memory_pair
from encbilat.record import NODE_COLUMNS as NODE_COLUMNS
from encbilat.record import TRIAL_COLUMNS as TRIAL_COLUMNS
from encbilat.record import NodeRecord as NodeRecord
from encbilat.record import NodeRecordBuilder as NodeRecordBuilder
from encbilat.record import TrialRecord as TrialRecord
from encbilat.trial.config import TrialConfig as TrialConfig
from encbilat.trial.metrics import compute_metrics as compute_metrics
from encbilat.trial.runner import SideCore as SideCore
from encbilat.trial.runner import TrialResult as TrialResult
from encbilat.trial.runner import run_trial as run_trial
from encbilat.trial.scenario import SCENARIOS as SCENARIOS
from encbilat.trial.scenario import Scenario as Scenario
from encbilat.trial.scenario import get_scenario as get_scenario

__all__ = [
    "NODE_COLUMNS",
    "SCENARIOS",
    "TRIAL_COLUMNS",
    "NodeRecord",
    "NodeRecordBuilder",
    "Scenario",
    "SideCore",
    "StepTransport",
    "TrialConfig",
    "TrialRecord",
    "TrialResult",
    "compute_metrics",
    "get_scenario",
    "memory_pair",
    "run_trial",
]
