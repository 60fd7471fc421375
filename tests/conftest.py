"""Shared fixtures: paths of the real samples copied into tests/data (licence notes beside them)."""

from pathlib import Path

import pytest

DATA_DIR = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The tests/data folder."""
    return DATA_DIR


@pytest.fixture(scope="session")
def womd_scenario_path() -> Path:
    """WOMD Scenario record 637f20cafde22ff8 (91 steps, 83 tracks, SDC 82, 301 map features)."""
    return DATA_DIR / "womd" / "motion_data_one_scenario.tfrecord"


@pytest.fixture(scope="session")
def womd_scenario_input_path() -> Path:
    """WOMD Scenario record ee519cf571686d19."""
    return DATA_DIR / "womd" / "womd_scenario_input.tfrecord"


@pytest.fixture(scope="session")
def womd_tf_example_path() -> Path:
    """WOMD tf.Example motion record a3bb37c25ce56418."""
    return DATA_DIR / "womd" / "motion_data_one_example.tfrecord"


@pytest.fixture(scope="session")
def av2_scenario_dir() -> Path:
    """The Argoverse 2 scenario folder (scenario parquet + log map json)."""
    return DATA_DIR / "av2"
