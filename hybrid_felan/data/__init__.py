"""Data sets: validated trajectory arrays, collections over robots, the generalised-force target, loaders of the
reference sets."""

from .batch import as_batch
from .decomposition import DECOMPOSITION_TERMS, TorqueDecomposition
from .dataset import FORMAT_VERSION, DatasetCollection, TrajectoryDataset, concatenate
from .target import (
    CONTACT_FREE_KEY, GeneralizedForceTarget, contact_reachable_rows, generalized_force_target, is_contact_free,
)
from .loaders import (
    DELAN_TEST_CHARACTERS, PANDA_GAZ2019_DELAY, PANDA_GAZ2019_OMEGA_F, SARCOS_DT, delan_test_trajectories,
    ResampledMotion, check_filter, fit_panda_gaz2019_delay, load_delan_character, load_panda_gaz2019, load_sarcos,
    panda_gaz2019_reference, resample_and_differentiate,
)
from .importers import dataset_from_log, import_csv, parse_column_map, read_csv
from .delay import DELAY_METADATA_KEY, DelayEstimate, advance_states, delay_regression_residual, estimate_sensor_delay

__all__ = [
    "DECOMPOSITION_TERMS", "TorqueDecomposition", "as_batch",
    "FORMAT_VERSION", "DatasetCollection", "TrajectoryDataset", "concatenate",
    "CONTACT_FREE_KEY", "GeneralizedForceTarget", "contact_reachable_rows", "generalized_force_target",
    "is_contact_free",
    "DELAN_TEST_CHARACTERS", "PANDA_GAZ2019_DELAY", "PANDA_GAZ2019_OMEGA_F", "SARCOS_DT", "delan_test_trajectories",
    "fit_panda_gaz2019_delay", "load_delan_character", "load_panda_gaz2019", "load_sarcos", "panda_gaz2019_reference",
    "ResampledMotion", "check_filter", "resample_and_differentiate",
    "dataset_from_log", "import_csv", "parse_column_map", "read_csv",
    "DELAY_METADATA_KEY", "DelayEstimate", "advance_states", "delay_regression_residual", "estimate_sensor_delay",
]
