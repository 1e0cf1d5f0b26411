//! The shared-token check applied to every call of the evolution service.

use tonic::{Request, Status};

/// Metadata key carrying the token, as `Bearer <token>`.
pub const AUTHORIZATION: &str = "authorization";

/// Compares in time independent of where the strings differ, so the token cannot be guessed
/// byte by byte from response times.
pub(crate) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// An interceptor that lets a call through only with the right token (or when none is set).
pub fn check_token(
    token: Option<String>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |request: Request<()>| {
        let Some(expected) = &token else {
            return Ok(request);
        };
        let given = request
            .metadata()
            .get(AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(t) if constant_time_eq(t.as_bytes(), expected.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated("wrong token")),
            None => Err(Status::unauthenticated(
                "this coordinator requires a token (authorization: Bearer <token>)",
            )),
        }
    }
}

/// Reads a token from an environment variable or a file (never from the command line, where
/// other users could read it in the process list). Surrounding whitespace is ignored.
pub fn load_token(env_var: &str, file: Option<&std::path::Path>) -> anyhow::Result<Option<String>> {
    use anyhow::Context;
    if let Some(path) = file {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading token file {}", path.display()))?;
        let token = text.trim().to_string();
        anyhow::ensure!(!token.is_empty(), "token file {} is empty", path.display());
        return Ok(Some(token));
    }
    // Set but empty is a mistake (a secret that failed to load), not a wish to run open.
    match std::env::var(env_var) {
        Ok(v) if !v.trim().is_empty() => Ok(Some(v.trim().to_string())),
        Ok(_) => anyhow::bail!(
            "{env_var} is set but empty: set the token, or unset {env_var} to run without one"
        ),
        Err(std::env::VarError::NotUnicode(_)) => {
            anyhow::bail!("{env_var} is not valid UTF-8")
        }
        Err(std::env::VarError::NotPresent) => Ok(None),
    }
}
