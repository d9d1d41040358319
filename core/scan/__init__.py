"""Scans in: file formats, dataset layouts, the registered body, distance queries."""
from .io import Scan, load_scan, save_scan
from .layouts import CustomHumans, THuman2, open_dataset
from .registration import RegisteredBody, check_registration, load_body_mesh, load_body_params

__all__ = ["Scan", "load_scan", "save_scan", "CustomHumans", "THuman2", "open_dataset", "RegisteredBody",
           "check_registration", "load_body_mesh", "load_body_params"]
