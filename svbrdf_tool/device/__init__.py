"""Device model: LEDs, camera, sample region, radiometry."""

from .camera import Camera, look_at_camera
from .model import Device, device_from_json, load_device
from .presets import DEVICE_PRESETS

__all__ = ["Camera", "Device", "DEVICE_PRESETS", "device_from_json", "load_device", "look_at_camera"]
