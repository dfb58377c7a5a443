//! The learner's bearer-token check: one place decides whether a call is authenticated.

use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>` on every call when a token is configured; `on_reject`
/// is called for each refused call (the learner counts them).
pub fn bearer_interceptor(
    token: Option<String>,
    on_reject: impl Fn() + Clone + Send + Sync + 'static,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        let Some(token) = &token else { return Ok(req) };
        if bearer_matches(req.metadata(), token) {
            Ok(req)
        } else {
            on_reject();
            Err(Status::unauthenticated("missing or invalid bearer token"))
        }
    }
}

/// Whether the metadata carries `authorization: Bearer <token>`, exactly once: a call with two
/// `authorization` entries is refused whatever they hold (proxies and servers disagree on which
/// one counts).
pub fn bearer_matches(metadata: &tonic::metadata::MetadataMap, token: &str) -> bool {
    let mut all = metadata.get_all("authorization").iter();
    let (first, second) = (all.next(), all.next());
    if second.is_some() {
        return false;
    }
    first
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()))
}

/// Compares without an early exit, so the time taken does not reveal the matching prefix.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_bearer_token_passes() {
        let mut md = tonic::metadata::MetadataMap::new();
        assert!(!bearer_matches(&md, "s3cret"));
        md.insert("authorization", "Bearer s3cret".parse().unwrap_or_else(|_| unreachable!()));
        assert!(bearer_matches(&md, "s3cret"));
        assert!(!bearer_matches(&md, "s3cre"));
        assert!(!bearer_matches(&md, "s3cret!"));
        md.insert("authorization", "s3cret".parse().unwrap_or_else(|_| unreachable!()));
        assert!(!bearer_matches(&md, "s3cret"), "the Bearer prefix is required");
        md.insert("authorization", "Bearer s3cret".parse().unwrap_or_else(|_| unreachable!()));
        md.append("authorization", "Bearer s3cret".parse().unwrap_or_else(|_| unreachable!()));
        assert!(!bearer_matches(&md, "s3cret"), "two authorization entries are refused");
    }
}
