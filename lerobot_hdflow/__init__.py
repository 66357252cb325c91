"""HDFlow (Hierarchical Diffusion-Flow planning) as a LeRobot policy plugin.

Importing this package registers ``--policy.type=hdflow`` and the plain behaviour-cloning baseline
``--policy.type=bc_mlp`` (the success tables' "BC"); LeRobot finds `HDFlowPolicy` in ``modeling_hdflow`` and
`make_hdflow_pre_post_processors` in ``processor_hdflow`` by naming convention (and likewise in ``bc_mlp/``).
"""

from .bc_mlp import BCMLPConfig
from .configuration_hdflow import HDFlowConfig
from .processor_hdflow import FeatureCheckProcessorStep  # registered for loading saved preprocessors

__all__ = ["BCMLPConfig", "FeatureCheckProcessorStep", "HDFlowConfig"]
