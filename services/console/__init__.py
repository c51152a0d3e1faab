"""rainbot console: e-stop, run control and approvals from any browser or phone (a small web gateway)."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo("console", "rainbot.services.console.gateway:ConsoleService",
                      "the browser console (e-stop, run control, approvals) on one page",
                      config="rainbot.services.console.config:ConsoleConfig")
