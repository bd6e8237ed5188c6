//! Lists: the query string read strictly (an unknown or repeated parameter is a 400 naming
//! it), the page asked for (`limit`, `cursor`, `order`) and the envelope every collection is
//! answered in: `{items, next_cursor, next}`, where `next` is the link to the following page
//! (the same filters, the cursor after the last item) and both are `null` on the last page.
//!
//! A cursor is opaque to clients: the order it belongs to, the last item's sort key and id,
//! in hexadecimal (`store::lists` pages on them). A cursor of another order is refused.

use super::ApiError;
use crate::store::{Cursor, DEFAULT_PAGE, MAX_PAGE, Page, PageRequest, hex};
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use serde::Serialize;
use utoipa::ToSchema;

/// A page of a collection.
#[derive(Serialize, ToSchema)]
pub struct List<T> {
    pub items: Vec<T>,
    /// The `cursor` of the next page; `null` on the last page.
    pub next_cursor: Option<String>,
    /// The path and query of the next page (same filters); `null` on the last page.
    pub next: Option<String>,
}

/// The query string: every name with its values, in order, percent-decoded.
pub struct QueryParams {
    path: String,
    pairs: Vec<(String, String)>,
}

impl<S: Send + Sync> FromRequestParts<S> for QueryParams {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        let query = parts.uri.query().unwrap_or("");
        let pairs = form_urlencoded::parse(query.as_bytes())
            .map(|(k, v)| (k.into_owned(), v.into_owned()))
            .collect();
        Ok(QueryParams {
            path: parts.uri.path().to_string(),
            pairs,
        })
    }
}

impl QueryParams {
    /// A 400 for any parameter not in `known`.
    pub fn only(&self, known: &[&str]) -> Result<(), ApiError> {
        match self
            .pairs
            .iter()
            .find(|(k, _)| !known.contains(&k.as_str()))
        {
            Some((k, _)) => Err(ApiError::BadRequest(format!(
                "query parameter {k:?} is not known here (known: {})",
                known.join(", ")
            ))),
            None => Ok(()),
        }
    }

    /// The one value of `name`; a 400 when it is given twice.
    pub fn one(&self, name: &str) -> Result<Option<&str>, ApiError> {
        let mut values = self.pairs.iter().filter(|(k, _)| k == name);
        let first = values.next().map(|(_, v)| v.as_str());
        if values.next().is_some() {
            return Err(ApiError::BadRequest(format!(
                "query parameter {name}: given more than once"
            )));
        }
        Ok(first)
    }

    /// Every value of `name` (repeated, `a&name=b`, or comma-separated), each one of `allowed`.
    pub fn any_of(&self, name: &str, allowed: &[&str]) -> Result<Vec<String>, ApiError> {
        let mut out = Vec::new();
        for (_, v) in self.pairs.iter().filter(|(k, _)| k == name) {
            for part in v.split(',') {
                if !allowed.contains(&part) {
                    return Err(ApiError::BadRequest(format!(
                        "query parameter {name}: {part:?} is not one of {}",
                        allowed.join(", ")
                    )));
                }
                if !out.iter().any(|o| o == part) {
                    out.push(part.to_string());
                }
            }
        }
        Ok(out)
    }

    /// A non-empty text of at most `max` characters.
    pub fn text(&self, name: &str, max: usize) -> Result<Option<String>, ApiError> {
        match self.one(name)? {
            None => Ok(None),
            Some(v) if v.is_empty() || v.chars().count() > max => Err(ApiError::BadRequest(
                format!("query parameter {name}: must be 1 to {max} characters"),
            )),
            Some(v) => Ok(Some(v.to_string())),
        }
    }

    /// An RFC 3339 time, in ms.
    pub fn time(&self, name: &str) -> Result<Option<i64>, ApiError> {
        self.one(name)?
            .map(|v| {
                super::time::parse_ms(v)
                    .map_err(|e| ApiError::BadRequest(format!("query parameter {name}: {e}")))
            })
            .transpose()
    }

    /// `limit` and `cursor`, for a list in `order` (whose cursors carry it).
    pub fn page(&self, order: &str, descending: bool) -> Result<PageRequest, ApiError> {
        let limit = match self.one("limit")? {
            None => DEFAULT_PAGE,
            Some(v) => match v.parse::<i64>() {
                Ok(n) if (1..=MAX_PAGE).contains(&n) => n,
                _ => {
                    return Err(ApiError::BadRequest(format!(
                        "query parameter limit: must be an integer from 1 to {MAX_PAGE}, not {v:?}"
                    )));
                }
            },
        };
        let after = match self.one("cursor")? {
            None => None,
            Some(c) => Some(decode_cursor(c, order).ok_or_else(|| {
                ApiError::BadRequest(format!(
                    "query parameter cursor: {c:?} is not a cursor of this list in order {order:?}"
                ))
            })?),
        };
        Ok(PageRequest {
            limit,
            after,
            descending,
        })
    }

    /// The answer: the page's items and the link to the next page.
    pub fn list<T, U>(&self, order: &str, page: Page<T>, view: impl Fn(&T) -> U) -> List<U> {
        let next_cursor = page.next.as_ref().map(|c| encode_cursor(c, order));
        let next = next_cursor.as_ref().map(|c| {
            let mut q = form_urlencoded::Serializer::new(String::new());
            for (k, v) in self.pairs.iter().filter(|(k, _)| k != "cursor") {
                q.append_pair(k, v);
            }
            q.append_pair("cursor", c);
            format!("{}?{}", self.path, q.finish())
        });
        List {
            items: page.items.iter().map(view).collect(),
            next_cursor,
            next,
        }
    }
}

fn encode_cursor(c: &Cursor, order: &str) -> String {
    hex(format!("{order}\n{}\n{}", c.key, c.id).as_bytes())
}

fn decode_cursor(text: &str, order: &str) -> Option<Cursor> {
    if !text.len().is_multiple_of(2) || text.len() > 1024 {
        return None;
    }
    let bytes: Option<Vec<u8>> = (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(text.get(i..i + 2)?, 16).ok())
        .collect();
    let plain = String::from_utf8(bytes?).ok()?;
    let mut parts = plain.splitn(3, '\n');
    if parts.next()? != order {
        return None;
    }
    let key = parts.next()?.parse().ok()?;
    let id = parts.next()?.to_string();
    Some(Cursor { key, id })
}

/// The description of the `limit` parameter in the document.
pub const LIMIT_DOC: &str = "items on the page, 1 to 1000 (default 100)";
/// The description of the `cursor` parameter in the document.
pub const CURSOR_DOC: &str = "the `next_cursor` of the page before";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cursors_round_trip_and_belong_to_their_order() {
        let c = Cursor {
            key: 1_734_000_000_123,
            id: "0193b5a8-7c3e-7000-8000-000000000001".into(),
        };
        let text = encode_cursor(&c, "-created_at");
        assert_eq!(decode_cursor(&text, "-created_at"), Some(c));
        assert_eq!(decode_cursor(&text, "created_at"), None);
        assert_eq!(decode_cursor("zz", "created_at"), None);
        assert_eq!(decode_cursor("abc", "created_at"), None);
    }
}
