"""rainbot camera service: the true position of the carriage (an ArUco marker) beside the commanded one."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo("camera", "rainbot.services.camera.service:CameraService",
                      "run the camera service (a webcam over the deck: the carriage's measured position)",
                      twin="rainbot.services.camera.twin:draw",
                      config="rainbot.services.camera.config:CameraConfig",
                      watches=("gantry/state",))  # it compares what it sees with where the gantry says it is
