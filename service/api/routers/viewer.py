"""The browser viewer (``/viewer``) and the interactive docs (``/docs``, ``/redoc``), all served from the package's
static files (``service/api/static``; the JavaScript bundles are built from npm packages by ``web/build.mjs``), so
they work without internet."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
STATIC_URL = "/static"
BUNDLE_URL = f"{STATIC_URL}/bundle"

# Images, fonts and fetches only from this service: a bundled asset that links elsewhere (ReDoc's logo) is refused by
# the browser instead of reaching out (the scripts and styles are all served from here already).
OFFLINE_CSP = "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'"

router = APIRouter()


def mount_static(app: FastAPI) -> None:
    """Serve ``service/api/static`` at ``/static``."""
    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="static")


@router.get("/viewer", response_class=FileResponse, tags=["viewer"], operation_id="viewer",
            responses={200: {"content": {"text/html": {}}, "description": "The viewer page"}},
            summary="Browser viewer: submit a whole-body job, watch its progress, orbit the result; `?job=<id>` "
                    "opens a finished job")
async def viewer_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "viewer" / "index.html", media_type="text/html",
                        headers={"Content-Security-Policy": OFFLINE_CSP})


@router.get("/docs", include_in_schema=False)
async def swagger_ui(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    page = get_swagger_ui_html(openapi_url=f"{root}{request.app.openapi_url}", title=f"{request.app.title} — docs",
                               swagger_js_url=f"{root}{BUNDLE_URL}/swagger-ui-bundle.js",
                               swagger_css_url=f"{root}{BUNDLE_URL}/swagger-ui.css",
                               swagger_favicon_url=f"{root}{STATIC_URL}/viewer/favicon.svg",
                               swagger_ui_parameters={"validatorUrl": None,  # no badge from an outside host
                                                      "persistAuthorization": True})
    page.headers["Content-Security-Policy"] = OFFLINE_CSP
    return page


@router.get("/redoc", include_in_schema=False)
async def redoc(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    page = get_redoc_html(openapi_url=f"{root}{request.app.openapi_url}", title=f"{request.app.title} — ReDoc",
                          redoc_js_url=f"{root}{BUNDLE_URL}/redoc.standalone.js",
                          redoc_favicon_url=f"{root}{STATIC_URL}/viewer/favicon.svg", with_google_fonts=False)
    page.headers["Content-Security-Policy"] = OFFLINE_CSP
    return page
