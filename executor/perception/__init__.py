"""The executor's perception: objects on the table from one depth image, no models.

- :mod:`~telegrasp.executor.perception.cloud`: depth buffer -> table-frame point cloud;
- :mod:`~telegrasp.executor.perception.segment`: self-filter, fixture mask, clustering, ids;
- :mod:`~telegrasp.executor.perception.model`: completed height field and object point poles;
- :mod:`~telegrasp.executor.perception.scanner`: the PyBullet shell (render, then the above).
"""

from telegrasp.executor.perception.model import ObjectModel, build_model
from telegrasp.executor.perception.scanner import Candidate, Scanner, ScanReport

__all__ = ["Candidate", "ObjectModel", "ScanReport", "Scanner", "build_model"]
