"""rainbot sensor service: the colour sensors over the mixing vessel."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo("sensor", "rainbot.services.sensor.service:SensorService",
                      "run the sensor service (AS7341 bridge or I2C, GY-33, TCS34725)",
                      client="rainbot.services.sensor.client:SensorClient",
                      twin="rainbot.services.sensor.twin:draw",
                      config="rainbot.services.sensor.config:SensorConfig")
