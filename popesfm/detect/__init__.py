"""The open-world detector of POPE: find the prompted object in a target image (:mod:`.detector`), with
its settings (:mod:`.config`), the proposal guides (:mod:`.guides`) and the subject prior (:mod:`.subject`)."""

from .config import CRITERION, SIGMA, DetectConfig, DetectionError
from .detector import Detection, Detector

__all__ = ["CRITERION", "SIGMA", "DetectConfig", "Detection", "DetectionError", "Detector"]
