"""Open-vocabulary detectors behind one contract: ``Detector.detect(requests)``."""

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError
from ovla_data.detect.registry import list_detectors, make_detector

__all__ = ["DetectionRequest", "Detections", "Detector", "DetectorError", "list_detectors",
           "make_detector"]
