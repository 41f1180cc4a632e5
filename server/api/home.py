"""``GET /``: what a person finds at the service's address.

A short page that says where the interactive docs are, where the admin token comes from and
which three calls label a pair: HTML for browsers, JSON for clients that ask for it, plain
text otherwise (``curl http://127.0.0.1:8000/``). When the service knows its web UI
(``--ui-url``, as ``make run`` sets it), the page leads with a link to it: that is where a
person labels.
"""

from __future__ import annotations

import html
import json
import re
import textwrap

from fastapi import APIRouter, Request, Response

from server.api.deps import API_PREFIX, StrictRoute

router = APIRouter(route_class=StrictRoute)

TITLE = "fapl labelling service"
TOKEN = (
    "Every /api/v1 route needs the header 'Authorization: Bearer <token>'. "
    "`fapl run` (make run) creates the admin account on its first start, prints its token "
    "and keeps it in <dir>/admin-token (runs/admin-token for make run). More accounts: "
    "`fapl raters add NAME --role rater|operator|admin --db URL`, with the service's database."
)
# (method, path, what it does): labelling a pair over the API.
LABEL_CALLS = (
    ("POST", f"{API_PREFIX}/pairs/next", "lease a pair: query_id, display_order, segments A, B"),
    ("GET", f"{API_PREFIX}/segments/{{id}}/records", "a segment's steps to replay (NDJSON)"),
    (
        "POST",
        f"{API_PREFIX}/judgements",
        'judge it: {"query_id", "label": [1,0] | [0,1] | [0.5,0.5] (A, B in database '
        'order), "display_order", "time_to_decide_ms"}',
    ),
)
WALKTHROUGH_SECTION = "Label a pair (HTTP API)"
WALKTHROUGH = f"The README's section '{WALKTHROUGH_SECTION}' walks through them with curl."
# Media types this route answers in; on a tie in the client's Accept header the first wins.
_MEDIA_TYPES = ("text/plain", "text/html", "application/json")


def _links(base: str) -> dict[str, str]:
    return {
        "docs": f"{base}/docs",
        "openapi": f"{base}/openapi.json",
        "health": f"{base}/healthz",
    }


# Links are absolute (base: the URL the client used, with any root path) so that the plain
# text can be copied into a browser or a curl command; paths stay paths.
UI = "Label in the browser (the web UI; open your invite link): "


def _as_json(base: str, root: str, ui: str | None = None) -> str:
    calls = [{"method": m, "path": root + p, "what": w} for m, p, w in LABEL_CALLS]
    extra = {} if ui is None else {"ui": ui}
    return json.dumps({"service": TITLE, **extra, **_links(base), "token": TOKEN, "label": calls})


def _as_text(base: str, root: str, ui: str | None = None) -> str:
    links = _links(base)
    lines = [
        TITLE,
        "",
        *([] if ui is None else [UI + ui, ""]),
        f"Interactive API docs: {links['docs']} (schema: {links['openapi']})",
        "",
        *textwrap.wrap(TOKEN, 88),
        "",
        "Label a pair:",
        *(f"  {m:<4} {root + p:<36} {w}" for m, p, w in LABEL_CALLS),
        WALKTHROUGH,
    ]
    return "\n".join(lines) + "\n"


def _as_html(base: str, root: str, ui: str | None = None) -> str:
    def e(text: str) -> str:  # escaped, `code` spans as <code>
        return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text))

    links = _links(base)
    rows = "".join(
        f"<tr><td>{m}</td><td><code>{e(root + p)}</code></td><td>{e(w)}</td></tr>"
        for m, p, w in LABEL_CALLS
    )
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{TITLE}</title>'
        f"</head><body><h1>{TITLE}</h1>"
        + ("" if ui is None else f'<p><strong>{e(UI)}<a href="{e(ui)}">{e(ui)}</a></strong></p>')
        + f'<p>Interactive API docs: <a href="{e(links["docs"])}">{e(links["docs"])}</a> '
        f'(schema: <a href="{e(links["openapi"])}">{e(links["openapi"])}</a>)</p>'
        f"<p>{e(TOKEN)}</p><h2>Label a pair</h2><table>{rows}</table>"
        f"<p>{e(WALKTHROUGH)}</p></body></html>\n"
    )


def _quality(accept: str, media_type: str) -> tuple[float, int]:
    """(q, specificity) of ``media_type`` under ``accept``: the q of the most specific range
    that matches it (``text/plain;q=0, */*`` refuses text/plain), (0, -1) if none does."""
    kind = media_type.split("/")[0]
    best = (-1, 0.0)
    for part in accept.split(","):
        rng, *params = (x.strip() for x in part.split(";"))
        specificity = {media_type: 2, f"{kind}/*": 1, "*/*": 0}.get(rng.lower())
        if specificity is None:
            continue
        q = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        best = max(best, (specificity, q))
    return best[1], best[0]


def choose_media_type(accept: str | None) -> str:
    """The media type to answer an ``Accept`` header with (text/plain when it says nothing
    this route offers)."""
    if not accept:
        return _MEDIA_TYPES[0]
    scores = [(_quality(accept, t), -i, t) for i, t in enumerate(_MEDIA_TYPES)]
    (q, _), _, best = max(scores)
    return best if q > 0 else _MEDIA_TYPES[0]


@router.get("/", include_in_schema=False)
async def home(request: Request) -> Response:
    """Where the docs and the token are, and how to label (see the module docstring)."""
    root = request.scope.get("root_path", "").rstrip("/")
    base = str(request.base_url).rstrip("/")
    media_type = choose_media_type(request.headers.get("accept"))
    render = {"text/html": _as_html, "application/json": _as_json}.get(media_type, _as_text)
    body = render(base, root, request.app.state.fapl.settings.ui_url)
    return Response(body, media_type=media_type, headers={"Vary": "Accept"})
