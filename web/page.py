"""viser's own page, served with one small script of ours added to its ``<head>``.

The script does what viser's client cannot be asked to do:

1. **The invite token.** An invite link is ``http://UI/#token=fapl_...``: the token rides in
   the URL fragment, which browsers never send to a server (it stays out of access logs).
   The script moves it into the page's localStorage, under the name viser's
   ``client.local_storage`` reads (viser prefixes every key it manages with
   ``viser-user:``), and removes it from the address bar. On a reload the token is still
   in localStorage, so the session resumes; a new invite link replaces it.
2. **No stray activation.** After a mouse click on a button, a checkbox or a slider, it
   keeps the keyboard focus: the space bar (our play/pause hotkey) would click the button
   again or flip the checkbox, the arrows would move the slider. The script takes the focus
   off what was clicked, so keys only ever mean their hotkeys.

3. **Keys are ours.** viser's viewer moves its camera with W A S D Q E and the arrows; here
   those keys are hotkeys (tele-op, scrubbing), so they stop at the page's root element:
   the hotkeys, registered there, still see them; the camera, listening further up, does
   not.
4. **Software WebGL.** Where the browser has no GPU and draws WebGL on its CPU
   (SwiftShader, llvmpipe), the scene's canvas is created without multisampling
   (``antialias: false``) and drawn at :data:`SOFTWARE_DPR` device pixels per CSS pixel
   (viser's own ``fixedDpr`` setting, which the script adds to the page's address before
   viser's client reads it): on a CPU, multisampling and the pixel count are most of every
   frame's cost, and while the browser draws a frame its page can do nothing else (not
   even take the next pair from the socket). viser's adaptive resolution, which otherwise
   lowers the resolution step by step to a fifth while frames are slow, is off then: the
   view stays as sharp as :data:`SOFTWARE_DPR` makes it. An address that names
   ``fixedDpr`` itself keeps its value. A browser with a GPU gets viser's canvas unchanged.

5. **Messages at once.** viser's client receives the socket's messages in a web worker,
   which hands them to the page at the pace the server sent them (it smooths animation):
   a message that follows close on others was held back by up to ~100 ms, the next pair
   after a judgement among them. The script gives that worker (only the one whose code
   handles viser's ``message_batch``) timers whose short delays (under 1 s: the pacing)
   are 0; its connection timeouts are kept. Messages keep their order (the worker hands
   them over one at a time).

Everything else is viser's client exactly as its wheel ships it (one self-contained
``index.html``, which loads nothing from outside the machine).
"""

from __future__ import annotations

import json
import logging
import tempfile
import threading
from pathlib import Path

import viser
import viser.infra

__all__ = [
    "SOFTWARE_DPR",
    "TOKEN_KEY",
    "VISER_STORAGE_PREFIX",
    "patched_index",
    "make_viser_server",
]

#: The localStorage key (as ``client.local_storage`` names it) holding the rater's token.
TOKEN_KEY = "fapl-token"
#: viser's client stores ``local_storage`` keys under this prefix (its MessageHandler.tsx).
VISER_STORAGE_PREFIX = "viser-user:"
#: Device pixels per CSS pixel of the scene where WebGL runs in software (no GPU): half
#: the resolution in each direction, a quarter of the pixels to draw.
SOFTWARE_DPR = 0.75

_SCRIPT = """<script>
(function () {
  var take = function () {
    var m = /(?:^#|&)token=([^&]+)/.exec(window.location.hash);
    if (!m) { return false; }
    try { localStorage.setItem(__TOKEN_KEY__, decodeURIComponent(m[1])); } catch (e) {}
    history.replaceState(null, "", window.location.pathname + window.location.search);
    return true;
  };
  take();
  // An invite link pasted into an open tab changes only the fragment: sign in anew.
  window.addEventListener("hashchange", function () { if (take()) { location.reload(); } });
  var SELECT = "button, [role=slider], input[type=checkbox]";
  var release = function (e) {
    var el = e.target && e.target.closest ? e.target.closest(SELECT) : null;
    if (el) { setTimeout(function () { el.blur(); }, 0); }
  };
  document.addEventListener("click", release, true);
  document.addEventListener("pointerup", release, true);
  var CAMERA_KEYS = /^(Key[WASDQE]|Arrow(Up|Down|Left|Right))$/;
  document.documentElement.addEventListener("keydown", function (e) {
    var t = e.target;
    var typing = t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable);
    if (!typing && CAMERA_KEYS.test(e.code)) { e.stopPropagation(); }
  });
  // Without a GPU (SwiftShader, llvmpipe) the browser's CPU draws every WebGL frame, and
  // multisampling is a good share of each: there the scene is drawn without it.
  var getContext = HTMLCanvasElement.prototype.getContext;
  var software = null;
  var isSoftware = function () {
    if (software !== null) { return software; }
    software = false;
    try {
      var gl = getContext.call(document.createElement("canvas"), "webgl2");
      if (gl) {
        var info = gl.getExtension("WEBGL_debug_renderer_info");
        var name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
        software = /SwiftShader|llvmpipe|softpipe|Software/i.test(name);
        var lose = gl.getExtension("WEBGL_lose_context");
        if (lose) { lose.loseContext(); }
      }
    } catch (e) {}
    return software;
  };
  HTMLCanvasElement.prototype.getContext = function (type, attrs) {
    if ((type === "webgl2" || type === "webgl") && isSoftware()) {
      attrs = Object.assign({}, attrs || {}, {antialias: false});
    }
    return getContext.call(this, type, attrs);
  };
  // viser's socket worker paces the messages it hands the page to the rate the server sent
  // them (smoothing animation): a message that follows close on others waits up to ~100
  // ms. Here the next pair must show the moment it comes: the worker's short timers (< 1
  // s, the pacing) run at once; its long ones (connection timeouts) are kept.
  var NativeWorker = window.Worker;
  var PRELUDE = "(function () { var st = self.setTimeout; self.setTimeout = function (f, ms) {" +
    " var rest = Array.prototype.slice.call(arguments, 2);" +
    " return st.apply(self, [f, ms < 1000 ? 0 : ms].concat(rest)); }; })();\\n";
  if (NativeWorker) {
    window.Worker = function (url, options) {
      try {
        var u = String(url);
        if (u.indexOf("blob:") === 0) {
          var x = new XMLHttpRequest();
          x.open("GET", u, false);
          x.send();
          if (x.responseText.indexOf("message_batch") >= 0) {
            var code = new Blob([PRELUDE + x.responseText], {type: "text/javascript"});
            url = URL.createObjectURL(code);
          }
        }
      } catch (e) {}
      return new NativeWorker(url, options);
    };
    window.Worker.prototype = NativeWorker.prototype;
  }
  // ... and at a lower resolution: viser's client reads fixedDpr from the address.
  var params = new URLSearchParams(window.location.search);
  if (!params.has("fixedDpr") && isSoftware()) {
    params.set("fixedDpr", __SOFTWARE_DPR__);
    history.replaceState(null, "", window.location.pathname + "?" + params + window.location.hash);
  }
})();
</script>"""
SCRIPT = _SCRIPT.replace("__TOKEN_KEY__", json.dumps(VISER_STORAGE_PREFIX + TOKEN_KEY)).replace(
    "__SOFTWARE_DPR__", json.dumps(str(SOFTWARE_DPR))
)

_lock = threading.Lock()


def stock_index() -> Path:
    """The ``index.html`` viser's wheel ships (its whole client, self-contained)."""
    return Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"


def patched_index(source: Path | None = None) -> bytes:
    """viser's page with :data:`SCRIPT` as the first element of its ``<head>``.

    Raises RuntimeError naming the file when the page has no ``<head>`` (a viser upgrade
    changed its client): the token and focus handling would silently stop working.
    """
    path = source or stock_index()
    html = path.read_bytes()
    marker = b"<head>"
    if marker not in html:
        raise RuntimeError(f"{path}: no <head> to add fapl's script to (viser's page changed)")
    return html.replace(marker, marker + SCRIPT.encode(), 1)


def make_viser_server(
    host: str, port: int, *, label: str, verbose: bool = False
) -> viser.ViserServer:
    """A ViserServer on ``host:port`` that serves :func:`patched_index` as its page.

    viser serves its page from the directory given to its websocket server; we hand it a
    private directory holding the patched copy. viser moves to the next free port when
    ``port`` is taken: this raises OSError instead (``port`` 0 picks any free one).
    """
    if not verbose:  # websockets announces "server listening on ..." at INFO: not our news
        logging.getLogger("websockets.server").setLevel(logging.WARNING)
    root = Path(tempfile.mkdtemp(prefix="fapl-web-"))
    (root / "index.html").write_bytes(patched_index())
    original = viser.infra.WebsockServer

    class _PageServer(original):  # type: ignore[misc, valid-type]
        def __init__(self, *args, **kwargs):
            kwargs["http_server_root"] = root
            super().__init__(*args, **kwargs)

    with _lock:  # the class swap is visible to this construction only
        viser.infra.WebsockServer = _PageServer
        try:
            server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        finally:
            viser.infra.WebsockServer = original
    if port and server.get_port() != port:
        got = server.get_port()
        server.stop()
        raise OSError(f"cannot listen on {host}:{port}: the port is taken (viser offered {got})")
    return server
