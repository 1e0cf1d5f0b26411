//! The operator's page (`GET /`) and the JSON it reads (`GET /api/status`): read-only, drawn in
//! the browser from the JSON every two seconds, with nothing fetched from elsewhere.
//!
//! With a token set, both need it. A script sends `authorization: Bearer <token>`. A browser
//! cannot set that header on a page load, so `GET /` answers with a form that posts the token
//! (in the body, never in a URL that logs and histories keep) to `/login`, which sets an
//! HttpOnly, SameSite=Strict cookie. The cookie holds a hash of the token, not the token.

use super::auth::constant_time_eq;
use super::server::Shared;
use axum::Form;
use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::sync::Arc;
use std::time::Duration;

const PAGE: &str = include_str!("page.html");
const LOGIN: &str = include_str!("login.html");
const COOKIE: &str = "coordinator_session";
/// A wrong token waits this long, so that guessing is slow.
const WRONG_TOKEN_DELAY: Duration = Duration::from_millis(250);
/// Inline script and style of our own, data only from this origin.
const CSP: &str = "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; \
                   connect-src 'self'; img-src 'self' data:; form-action 'self'; \
                   frame-ancestors 'none'; base-uri 'none'";

#[derive(Clone)]
struct Page {
    shared: Arc<Shared>,
    /// The token, and the cookie value that stands for it.
    token: Option<(String, String)>,
}

/// The cookie's value for `token`: a hash, so that the browser never stores the token itself.
fn session(token: &str) -> String {
    hex::encode(Sha256::digest(format!("coordinator page session\n{token}")))
}

impl Page {
    fn authorized(&self, headers: &HeaderMap) -> bool {
        let Some((token, cookie)) = &self.token else {
            return true;
        };
        let bearer = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if bearer.is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes())) {
            return true;
        }
        headers
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().strip_prefix(COOKIE)?.strip_prefix('='))
            .any(|v| constant_time_eq(v.as_bytes(), cookie.as_bytes()))
    }
}

fn html(status: StatusCode, body: String) -> Response {
    let mut r = (status, body).into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/html; charset=utf-8"),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    secure(h);
    r
}

fn secure(h: &mut HeaderMap) {
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
}

fn login_page(status: StatusCode, message: &str) -> Response {
    html(status, LOGIN.replace("{message}", message))
}

async fn index(State(page): State<Page>, headers: HeaderMap) -> Response {
    if page.authorized(&headers) {
        html(StatusCode::OK, PAGE.to_string())
    } else {
        login_page(
            StatusCode::UNAUTHORIZED,
            "This coordinator requires its token.",
        )
    }
}

async fn status(State(page): State<Page>, headers: HeaderMap) -> Response {
    let (code, body) = if page.authorized(&headers) {
        let dashboard = page.shared.lock().dashboard();
        let reply = Reply {
            dashboard: &dashboard,
            token_required: page.token.is_some(),
        };
        match serde_json::to_string(&reply) {
            Ok(json) => (StatusCode::OK, json),
            Err(e) => (
                StatusCode::INTERNAL_SERVER_ERROR,
                serde_json::json!({ "error": format!("encoding the status: {e}") }).to_string(),
            ),
        }
    } else {
        (
            StatusCode::UNAUTHORIZED,
            serde_json::json!({
                "error": "this coordinator requires a token (authorization: Bearer <token>)"
            })
            .to_string(),
        )
    };
    let mut r = (code, body).into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    if code == StatusCode::UNAUTHORIZED {
        h.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    }
    secure(h);
    r
}

/// The JSON of `/api/status`: the run's snapshot, and whether the page asks for a token (it
/// then offers to log out).
#[derive(Serialize)]
struct Reply<'a> {
    #[serde(flatten)]
    dashboard: &'a super::run::Dashboard,
    token_required: bool,
}

#[derive(Deserialize)]
struct Login {
    token: String,
}

async fn login(State(page): State<Page>, Form(form): Form<Login>) -> Response {
    let Some((token, cookie)) = &page.token else {
        return redirect_home(None);
    };
    if !constant_time_eq(form.token.trim().as_bytes(), token.as_bytes()) {
        tokio::time::sleep(WRONG_TOKEN_DELAY).await;
        return login_page(StatusCode::UNAUTHORIZED, "Wrong token.");
    }
    redirect_home(Some(format!(
        "{COOKIE}={cookie}; HttpOnly; SameSite=Strict; Path=/"
    )))
}

async fn logout() -> Response {
    redirect_home(Some(format!(
        "{COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"
    )))
}

fn redirect_home(cookie: Option<String>) -> Response {
    let mut r = (StatusCode::SEE_OTHER, "").into_response();
    let h = r.headers_mut();
    h.insert(header::LOCATION, HeaderValue::from_static("/"));
    if let Some(c) = cookie.and_then(|c| HeaderValue::from_str(&c).ok()) {
        h.insert(header::SET_COOKIE, c);
    }
    secure(h);
    r
}

/// The page's routes; `token` as the RPCs have it.
pub(crate) fn router(shared: Arc<Shared>, token: Option<String>) -> Router {
    let page = Page {
        shared,
        token: token.map(|t| {
            let s = session(&t);
            (t, s)
        }),
    };
    Router::new()
        .route("/", get(index))
        .route("/api/status", get(status))
        .route("/login", post(login))
        .route("/logout", post(logout))
        .with_state(page)
}
