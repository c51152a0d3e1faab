"""Opening a Zenoh session from the bench config (the only place zenoh.Config is built)."""

from __future__ import annotations

import json
import threading
from typing import Any

import zenoh

from .config import RouterConfig, ZenohConfig
from .errors import NotAlive

_log_once = threading.Lock()
_log_done = False


def _quiet_logs() -> None:
    global _log_done
    with _log_once:
        if not _log_done:
            zenoh.init_log_from_env_or("error")
            _log_done = True


def zenoh_config(zc: ZenohConfig, router: RouterConfig | None = None) -> zenoh.Config:
    c = zenoh.Config()

    def put(path: str, value: Any) -> None:
        c.insert_json5(path, json.dumps(value))

    put("mode", zc.mode)
    put("scouting/multicast/enabled", zc.multicast_scouting)
    put("timestamping/enabled", True)
    # The lease a session announces is the time after which its peer drops a silent link: ours is the
    # dead-man time, so a cut link is noticed on both sides within it (Zenoh's default is 10 s).
    put("transport/link/tx/lease", int(zc.deadman_s * 1000))
    if zc.mode == "router":
        listen = router.listen if router else zc.listen
        put("listen/endpoints", listen)
        if router and router.users_file:
            put("transport/auth/usrpwd/dictionary_file", router.users_file)
        put("connect/endpoints", router.connect if router else [])
    else:
        put("listen/endpoints", zc.listen)
        put("connect/endpoints", zc.connect)
    # Back to a restarted router (or a mended link between routers) within half a second (zenoh's default
    # backs off to 4 s).
    put("connect/retry", {"period_init_ms": 100, "period_max_ms": zc.reconnect_max_ms,
                          "period_increase_factor": 1.5})
    if zc.user is not None:
        put("transport/auth/usrpwd/user", zc.user)
        put("transport/auth/usrpwd/password", zc.password or "")
    for k, v in zc.tls.items():
        put(f"transport/link/tls/{k}", v)
    for k, v in zc.extra.items():
        put(k, v)
    return c


def open_session(zc: ZenohConfig, router: RouterConfig | None = None) -> zenoh.Session:
    _quiet_logs()
    try:
        return zenoh.open(zenoh_config(zc, router))
    except zenoh.ZError as exc:
        where = ", ".join(zc.connect or zc.listen) or "(no endpoint configured)"
        raise NotAlive(f"cannot open the bus session ({where}): is the router running (rainbot-svc router, "
                       f"or rainbot-svc up)? [{str(exc).split(' at ')[0]}]", code="no_router") from exc


def open_router(router: RouterConfig, base: ZenohConfig | None = None) -> zenoh.Session:
    zc = (base or ZenohConfig()).model_copy(update={"mode": "router"})
    return open_session(zc, router)
