//! Optional bearer-token auth for both APIs; health, readiness and metrics stay open.

use std::sync::Arc;

/// The accepted tokens; empty means every request is allowed.
#[derive(Clone, Default)]
pub struct Auth {
    tokens: Arc<Vec<String>>,
}

impl Auth {
    pub fn new(tokens: Vec<String>) -> Self {
        Self {
            tokens: Arc::new(tokens),
        }
    }

    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    /// Checks an `Authorization` header value: `Bearer <token>`, or
    /// `Api-Key <token>` as openpi clients send it; the scheme in any case.
    pub fn allows(&self, header: Option<&str>) -> bool {
        if !self.enabled() {
            return true;
        }
        let Some((scheme, token)) = header.and_then(|h| h.trim().split_once(' ')) else {
            return false;
        };
        if !(scheme.eq_ignore_ascii_case("bearer") || scheme.eq_ignore_ascii_case("api-key")) {
            return false;
        }
        self.tokens
            .iter()
            .any(|t| constant_time_eq(t.as_bytes(), token.trim().as_bytes()))
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_tokens() {
        let auth = Auth::new(vec!["s3cret".into()]);
        assert!(auth.allows(Some("Bearer s3cret")));
        assert!(!auth.allows(Some("Bearer wrong")));
        assert!(!auth.allows(Some("s3cret")));
        assert!(auth.allows(Some("Api-Key s3cret")));
        assert!(auth.allows(Some("bearer s3cret")) && auth.allows(Some("BEARER s3cret")));
        assert!(!auth.allows(Some("Basic s3cret")));
        assert!(!auth.allows(Some("Api-Key wrong")));
        assert!(!auth.allows(None));
        assert!(Auth::default().allows(None));
    }
}
