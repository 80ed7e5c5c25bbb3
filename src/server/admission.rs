//! Who may open a stream: the API key check (`Authorization: Bearer KEY` or
//! `?token=KEY`) and the Origin allow-list for browser pages. A refused
//! request gets a plain HTTP error before any WebSocket upgrade, with the
//! same JSON `error` body the protocol uses. Pages of the allowed origins may
//! also read `/v1/model` and those refusals (CORS), which a page served from
//! elsewhere (the demo with `?server=`) needs.

use super::config::ServerConfig;
use super::protocol::error_json;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    MissingKey,
    BadKey,
    Origin(String),
    GoingAway,
}

impl Refusal {
    /// The `error` code and the metrics label.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::MissingKey | Self::BadKey => "unauthorized",
            Self::Origin(_) => "origin_not_allowed",
            Self::GoingAway => "going_away",
        }
    }

    fn status(&self) -> StatusCode {
        match self {
            Self::MissingKey | Self::BadKey => StatusCode::UNAUTHORIZED,
            Self::Origin(_) => StatusCode::FORBIDDEN,
            Self::GoingAway => StatusCode::SERVICE_UNAVAILABLE,
        }
    }

    fn message(&self) -> String {
        match self {
            Self::MissingKey => "an API key is required: send `Authorization: Bearer KEY` \
                                 or add `?token=KEY` to the URL"
                .into(),
            Self::BadKey => "the API key is not accepted".into(),
            Self::Origin(origin) => {
                format!("pages from {origin} may not open streams (see --allowed-origins)")
            }
            Self::GoingAway => "the server is shutting down".into(),
        }
    }
}

impl IntoResponse for Refusal {
    fn into_response(self) -> Response {
        let body = error_json(self.reason(), &self.message());
        let mut response = (self.status(), body).into_response();
        if matches!(self, Self::MissingKey | Self::BadKey) {
            let challenge = header::HeaderValue::from_static("Bearer");
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, challenge);
        }
        response
    }
}

/// Lets a cross-origin page whose origin may open streams read `response`.
pub fn share_with_page(
    config: &ServerConfig,
    headers: &HeaderMap,
    mut response: Response,
) -> Response {
    if let Some(origin) = headers.get(header::ORIGIN)
        && check_origin(&config.allowed_origins, headers).is_ok()
    {
        let response_headers = response.headers_mut();
        response_headers.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin.clone());
        response_headers.insert(header::VARY, header::HeaderValue::from_static("Origin"));
    }
    response
}

/// Checks the request's key and origin.
pub fn admit(
    config: &ServerConfig,
    headers: &HeaderMap,
    token: Option<&str>,
) -> Result<(), Refusal> {
    check_key(&config.api_keys, headers, token)?;
    check_origin(&config.allowed_origins, headers)
}

fn check_key(keys: &[String], headers: &HeaderMap, token: Option<&str>) -> Result<(), Refusal> {
    if keys.is_empty() {
        return Ok(());
    }
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|value| value.to_str().ok())
        .and_then(|value| value.strip_prefix("Bearer "));
    let offered = bearer.or(token).ok_or(Refusal::MissingKey)?;
    // Every key is compared in full, so the time taken does not tell how
    // much of a guess was right.
    let accepted = keys.iter().fold(false, |found, key| {
        found | equal_in_constant_time(key.as_bytes(), offered.trim().as_bytes())
    });
    if accepted {
        Ok(())
    } else {
        Err(Refusal::BadKey)
    }
}

fn equal_in_constant_time(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |diff, (x, y)| diff | (x ^ y)) == 0
}

/// Requests without an Origin (native clients) pass; a page's origin must be
/// the server's own (same host and port), listed, or `*` must be listed.
fn check_origin(allowed: &[String], headers: &HeaderMap) -> Result<(), Refusal> {
    let Some(origin) = headers.get(header::ORIGIN) else {
        return Ok(());
    };
    let origin = origin.to_str().unwrap_or_default().trim_end_matches('/');
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
    let authority = origin.split_once("://").map(|(_, rest)| rest);
    let same_origin = host.is_some() && authority == host;
    let listed = allowed
        .iter()
        .any(|entry| entry == "*" || entry.trim_end_matches('/').eq_ignore_ascii_case(origin));
    if same_origin || listed {
        Ok(())
    } else {
        Err(Refusal::Origin(origin.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(header::HeaderName, &str)]) -> HeaderMap {
        pairs
            .iter()
            .map(|(name, value)| (name.clone(), value.parse().unwrap()))
            .collect()
    }

    #[test]
    fn keys_from_header_or_token() {
        let keys = vec!["k1".to_string(), "secret".to_string()];
        let bearer = headers(&[(header::AUTHORIZATION, "Bearer secret")]);
        assert_eq!(check_key(&keys, &bearer, None), Ok(()));
        assert_eq!(check_key(&keys, &HeaderMap::new(), Some("k1")), Ok(()));
        assert_eq!(
            check_key(&keys, &HeaderMap::new(), Some("k2")),
            Err(Refusal::BadKey)
        );
        assert_eq!(
            check_key(&keys, &HeaderMap::new(), Some("secre")),
            Err(Refusal::BadKey)
        );
        assert_eq!(
            check_key(&keys, &HeaderMap::new(), None),
            Err(Refusal::MissingKey)
        );
        assert_eq!(check_key(&[], &HeaderMap::new(), None), Ok(()));
    }

    #[test]
    fn origins() {
        let none: Vec<String> = Vec::new();
        let own = headers(&[
            (header::ORIGIN, "http://127.0.0.1:8080"),
            (header::HOST, "127.0.0.1:8080"),
        ]);
        assert_eq!(check_origin(&none, &own), Ok(()));
        let other = headers(&[
            (header::ORIGIN, "https://evil.example"),
            (header::HOST, "127.0.0.1:8080"),
        ]);
        assert!(matches!(
            check_origin(&none, &other),
            Err(Refusal::Origin(_))
        ));
        let listed = vec!["https://evil.example".to_string()];
        assert_eq!(check_origin(&listed, &other), Ok(()));
        assert_eq!(check_origin(&["*".to_string()], &other), Ok(()));
        assert_eq!(check_origin(&none, &HeaderMap::new()), Ok(()));
    }
}
