"""The executor's perception: objects on the table from one depth image, no models.

- :mod:`~executor.perception.cloud`: depth buffer -> table-frame point cloud;
- :mod:`~executor.perception.segment`: self-filter, fixture mask, clustering, ids;
- :mod:`~executor.perception.model`: completed height field and object point poles;
- :mod:`~executor.perception.scanner`: the PyBullet shell (render, then the above).
"""

from executor.perception.model import ObjectModel, build_model
from executor.perception.scanner import Candidate, Scanner, ScanReport

__all__ = ["Candidate", "ObjectModel", "ScanReport", "Scanner", "build_model"]
