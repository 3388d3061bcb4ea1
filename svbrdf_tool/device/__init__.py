"""Device model: LEDs, camera, sample region, radiometry; the built-in presets and loading; LED neighbour tables (:mod:`.leds`)."""

from .camera import Camera, look_at_camera
from .load import load_device
from .model import Device, device_from_json
from .presets import DEVICE_PRESETS

__all__ = ["Camera", "Device", "DEVICE_PRESETS", "device_from_json", "load_device", "look_at_camera"]
