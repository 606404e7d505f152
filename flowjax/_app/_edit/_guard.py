"""What may reach the editor: who may load its page and open its websocket, and which
values the page may send.

Any web page open in the user's browser can reach a server on this machine. It can open
a websocket to it (browsers ask no server's permission for a websocket to another
origin: cross-site WebSocket hijacking), and by pointing a name of its own at 127.0.0.1
(DNS rebinding) it can even load the editor's page as a page of its own origin. So every
request, for the page or for its websocket, must

- name one of the editor's own hosts, with its port, in `Host` (a rebinding page sends
  its own name there);
- if it says which page it comes from (`Origin`, which browsers send with every
  websocket handshake), come from the editor's own page; and
- carry the session's token (unless the editor was started without one): in the query
  of the address printed at start (`?token=...`), or in the cookie that the page gets
  with it. viser's client opens its websocket at the page's address without the query,
  so for the page's own websocket the cookie carries the token.

viser (1.1) has no hook for this: its HTTP handler is a closure it gives to
`websockets.serve`. But the `websockets` server reads its `process_request` attribute
anew for every connection, so the gate wraps that attribute of the one server this
editor's viser runs.

And the values: viser casts a control's value from the page to the type the control
holds before any callback sees it (`float(True)` is `1.0`; `float("abc")` raises inside
its handler). The editor's screen sees each update first and refuses one whose value is
not of the control's kind.
"""

import asyncio
import dataclasses
import http
import ipaddress
import logging
import socket
import urllib.parse
from collections.abc import Awaitable, Callable
from secrets import compare_digest
from typing import Any

import numpy as np

from ._model import EditError, check_number

_log = logging.getLogger("flowjax.edit")

LOOPBACK = ("127.0.0.1", "localhost", "::1")
WILDCARD = ("0.0.0.0", "::", "")


def _ip(name: str) -> Any:
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return None
    mapped = getattr(ip, "ipv4_mapped", None)  # a dual-stack socket's view of IPv4
    return mapped if mapped is not None else ip


def _host_and_port(netloc: str, default_port: int) -> tuple[str, int] | None:
    # `netloc` as it may stand in `Host` or after the scheme in `Origin`: a host name or
    # an IP address (IPv6 in brackets) and an optional port, and nothing else.
    parts = urllib.parse.urlsplit("//" + netloc)
    try:
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname or parts.username is not None or parts.path or parts.query:
        return None
    return parts.hostname, default_port if port is None else port


@dataclasses.dataclass(frozen=True)
class Gate:
    """Who may use one editor's server.

    **Arguments:**

    - `host`: the address the server listens on. Its own hosts are `localhost`,
      `127.0.0.1` and `[::1]`; and `host` itself when it is another one. Listening on
      every interface (`0.0.0.0`, `::`), they are also this machine's name and the
      address a request came in on.
    - `port`: the port it listens on (requests must name it).
    - `token`: the session's secret, or `None` for none.
    """

    host: str
    port: int
    token: str | None

    @property
    def cookie(self) -> str:
        """The cookie's name (one per port: cookies are shared by all ports of a host)."""
        return f"flowjax-edit-{self.port}"

    def refusal(self, request: Any, local_address: Any = None) -> str | None:
        """Why `request` (a `websockets.http11.Request`) is refused, or `None`.

        `local_address`: the server's end of the connection (the address the client
        reached), which counts as the editor's own host when it listens on every
        interface."""
        local = local_address[0] if isinstance(local_address, tuple) else None
        hosts = request.headers.get_all("Host")
        if len(hosts) != 1:
            return "the request must name one host"
        host = _host_and_port(hosts[0], 80)
        if host is None or not self._own(*host, local):
            return f"{hosts[0]!r} is not this editor's host"
        origins = request.headers.get_all("Origin")
        if len(origins) > 1:
            return "the request names more than one origin"
        if origins and not self._own_origin(origins[0], local):
            return f"a page from {origins[0]!r} may not use this editor"
        if self.token is not None and not any(
            compare_digest(t.encode(), self.token.encode()) for t in self._tokens(request)
        ):
            return (
                "open the address printed when the editor started "
                "(it carries the session's ?token=...)"
            )
        return None

    def grant(self, request: Any, response: Any) -> None:
        """Give the page the token's cookie when it was loaded with `?token=...`."""
        if self.token is not None and any(
            compare_digest(t.encode(), self.token.encode()) for t in _query_tokens(request)
        ):
            response.headers["Set-Cookie"] = (
                f"{self.cookie}={self.token}; Path=/; HttpOnly; SameSite=Strict"
            )

    def _tokens(self, request: Any) -> list[str]:
        out = _query_tokens(request)
        for header in request.headers.get_all("Cookie"):
            for part in header.split(";"):
                name, _, value = part.strip().partition("=")
                if name == self.cookie:
                    out.append(value)
        return out

    def _own(self, name: str, port: int, local: str | None) -> bool:
        if port != self.port:
            return False
        name = name.lower()
        bound = self.host.strip("[]").lower()
        if name in LOOPBACK or (bound not in WILDCARD and name == bound):
            return True
        if bound in WILDCARD:
            if name == socket.gethostname().lower():
                return True
            ip, at = _ip(name), _ip(local) if local else None
            return ip is not None and ip == at
        return False

    def _own_origin(self, origin: str, local: str | None) -> bool:
        parts = urllib.parse.urlsplit(origin)
        default = {"http": 80, "https": 443}.get(parts.scheme)
        if default is None or parts.path or parts.query:
            return False  # including "null" (a sandboxed frame, a file)
        host = _host_and_port(parts.netloc, default)
        return host is not None and self._own(*host, local)


def _query_tokens(request: Any) -> list[str]:
    query = urllib.parse.urlsplit(request.path).query
    return urllib.parse.parse_qs(query).get("token", [])


def install_gate(server: Any, gate: Gate, timeout: float = 30.0) -> None:
    """Put `gate` in front of every request to the viser server `server` (a
    `viser.ViserServer`, just started): a refused request gets `403 Forbidden`, and the
    connections opened before the gate was in place are closed."""
    from websockets.asyncio.server import Server

    loop = server._websock_server._background_event_loop

    async def install() -> None:
        ws = None
        # viser keeps the websockets server in a local of the task that serves it.
        for task in asyncio.all_tasks():
            frame = getattr(task.get_coro(), "cr_frame", None)
            if frame is not None:
                ws = next((v for v in frame.f_locals.values() if isinstance(v, Server)), ws)
        if ws is None:
            raise RuntimeError(
                "flowjax edit: cannot find the websockets server inside viser, so it "
                "cannot check who connects; this viser version is not supported"
            )
        inner = ws.process_request

        async def process_request(connection, request):
            why = gate.refusal(request, connection.local_address)
            if why is not None:
                _log.warning("flowjax edit: refused %s: %s", request.path.partition("?")[0], why)
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"flowjax edit: {why}\n")
            response = inner(connection, request) if inner is not None else None
            if isinstance(response, Awaitable):
                response = await response
            if response is not None:
                gate.grant(request, response)
            return response

        # On the server's own loop, with no await in between: no connection can start
        # between the swap and the closing of those that came before it.
        ws.process_request = process_request
        for connection in list(ws.handlers):
            connection.transport.abort()

    asyncio.run_coroutine_threadsafe(install(), loop).result(timeout)


def screen_gui_updates(server: Any, screen: Callable[[Any], bool]) -> None:
    """Let `screen(message)` see every GUI update from a page before viser applies it;
    viser applies only those for which it returns true."""
    from viser import _messages

    ws, gui = server._websock_server, server.gui
    inner = gui._handle_gui_updates
    ws.unregister_handler(_messages.GuiUpdateMessage, inner)

    async def screened(client_id, message):
        try:
            ok = screen(message)
        except Exception:  # a broken screen lets nothing through
            _log.exception("flowjax edit: the GUI update screen failed")
            ok = False
        if ok:
            await inner(client_id, message)

    ws.register_handler(_messages.GuiUpdateMessage, screened)


def show_value(handle: Any) -> None:
    """Send a control's value to the pages again (after a refused update, the page that
    sent it shows its own value, not the editor's)."""
    handle._queue_update("value", handle._impl.value)


def page_value(raw: Any, like: Any, where: str) -> None:
    """Check a value from the page for a control that holds `like`; raises
    [`EditError`][flowjax.EditError] naming `where`.

    Booleans are not numbers, an integer control takes integers, a number control finite
    numbers that the scene's float dtype holds, a vector control as many numbers as it
    has. Values of other kinds of control are left to viser.
    """
    if isinstance(like, bool):
        if not isinstance(raw, bool):
            raise EditError([f"{where}: expected true or false, got {_show(raw)}"])
    elif isinstance(like, int):
        if not check_number(raw, where).is_integer():
            raise EditError([f"{where}: expected an integer, got {_show(raw)}"])
    elif isinstance(like, float):
        check_number(raw, where)
    elif isinstance(like, str):
        if not isinstance(raw, str):
            raise EditError([f"{where}: expected text, got {_show(raw)}"])
    elif isinstance(like, tuple):
        if not isinstance(raw, list | tuple) or len(raw) != len(like):
            raise EditError([f"{where}: expected {len(like)} values, got {_show(raw)}"])
        for i, (r, x) in enumerate(zip(raw, like)):
            page_value(r, x, f"{where}[{i}]")


def page_vector(raw: Any, n: int, where: str) -> np.ndarray:
    """`raw` (a gizmo's position or orientation from the page) as `n` floats, or
    [`EditError`][flowjax.EditError]."""
    arr = np.asarray(raw)
    if arr.shape != (n,) or arr.dtype.kind not in "iuf":
        raise EditError([f"{where}: expected {n} numbers, got {_show(raw)}"])
    return np.array([check_number(float(x), f"{where}[{i}]") for i, x in enumerate(arr)])


def _show(value: Any) -> str:
    from .._scene._read import describe

    if isinstance(value, np.ndarray):
        value = value.tolist()
    text = describe(value)
    return text if len(text) <= 60 else text[:57] + "..."
