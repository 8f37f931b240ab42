"""A run's configuration: its sections, the packaged configs, loading and validation.

The public names are those of ``runtime.config.sections``; ``runtime.config.spec`` has the
tools every section (a driver's too) is declared with.
"""

from runtime.config.sections import ARM_NAME as ARM_NAME  # noqa: F401
from runtime.config.sections import PER_JOINT as PER_JOINT
from runtime.config.sections import PLAIN_TASK as PLAIN_TASK
from runtime.config.sections import ROS_NAME as ROS_NAME
from runtime.config.sections import ROS_NAMESPACE as ROS_NAMESPACE
from runtime.config.sections import TEMPLATE_HEADER as TEMPLATE_HEADER
from runtime.config.sections import ArmConfig as ArmConfig
from runtime.config.sections import CartesianConfig as CartesianConfig
from runtime.config.sections import DriverConfig as DriverConfig
from runtime.config.sections import LearningConfig as LearningConfig
from runtime.config.sections import LimitsConfig as LimitsConfig
from runtime.config.sections import LogsConfig as LogsConfig
from runtime.config.sections import LoopConfig as LoopConfig
from runtime.config.sections import ModelConfig as ModelConfig
from runtime.config.sections import ResetConfig as ResetConfig
from runtime.config.sections import Ros2Config as Ros2Config
from runtime.config.sections import RunConfig as RunConfig
from runtime.config.sections import SafetyConfig as SafetyConfig
from runtime.config.sections import StatusConfig as StatusConfig
from runtime.config.sections import T as T
from runtime.config.sections import TaskConfig as TaskConfig
from runtime.config.sections import WaypointsConfig as WaypointsConfig
from runtime.config.sections import config_from_dict as config_from_dict
from runtime.config.sections import document_folder as document_folder
from runtime.config.sections import driver_settings as driver_settings
from runtime.config.sections import load_config as load_config
from runtime.config.sections import packaged_configs as packaged_configs
from runtime.config.sections import parse_driver_section as parse_driver_section
from runtime.config.sections import read_config_document as read_config_document
from runtime.config.sections import resolve_paths as resolve_paths
from runtime.config.sections import urdf_info as urdf_info
from runtime.config.sections import validate as validate
