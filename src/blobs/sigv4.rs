//! AWS Signature Version 4 for S3-compatible requests, in the `Authorization` header.
//!
//! The canonical request is the method, the URI-encoded path (`/` kept), the query sorted by
//! name with names and values URI-encoded, the signed headers (lower-case names, sorted, values
//! trimmed), their names joined by `;`, and the payload's SHA-256 in hex (`x-amz-content-sha256`,
//! which S3 requires to be signed too). The string to sign is `AWS4-HMAC-SHA256`, the time, the
//! scope `date/region/service/aws4_request` and the canonical request's SHA-256; the key is
//! derived from the secret by HMAC over the date, region, service and `aws4_request`. The unit
//! tests check it against the worked examples of Amazon's S3 documentation.

use hmac::{KeyInit, Mac};
use sha2::{Digest, Sha256};

/// An access key.
#[derive(Clone)]
pub struct Credentials {
    pub access_key_id: String,
    pub secret_access_key: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // the secret is never printed
        f.debug_struct("Credentials")
            .field("access_key_id", &self.access_key_id)
            .finish_non_exhaustive()
    }
}

/// The SHA-256 of an empty payload, in hex.
pub const EMPTY_SHA256: &str = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855";

/// A request to sign: `path` not yet encoded, `query` as name-value pairs not yet encoded,
/// `headers` with any case (`host` among them), `payload_sha256` in hex.
pub struct Request<'a> {
    pub method: &'a str,
    pub path: &'a str,
    pub query: &'a [(String, String)],
    pub headers: &'a [(String, String)],
    pub payload_sha256: &'a str,
}

/// URI-encodes `s` as SigV4 does: every byte but the unreserved `A-Z a-z 0-9 - . _ ~` as `%XX`,
/// and `/` kept when `keep_slash` (a path).
pub fn uri_encode(s: &str, keep_slash: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for &b in s.as_bytes() {
        match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => {
                out.push(b as char)
            }
            b'/' if keep_slash => out.push('/'),
            _ => out.push_str(&format!("%{b:02X}")),
        }
    }
    out
}

/// The query string as sent and as signed: sorted by encoded name, then value.
pub fn canonical_query(query: &[(String, String)]) -> String {
    let mut pairs: Vec<(String, String)> = query
        .iter()
        .map(|(k, v)| (uri_encode(k, false), uri_encode(v, false)))
        .collect();
    pairs.sort();
    pairs
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join("&")
}

fn sha256_hex(data: &[u8]) -> String {
    crate::store::hex(&Sha256::digest(data))
}

fn hmac(key: &[u8], data: &[u8]) -> Vec<u8> {
    let mut mac = <hmac::Hmac<Sha256> as KeyInit>::new_from_slice(key)
        .unwrap_or_else(|_| unreachable!("HMAC takes a key of any length"));
    mac.update(data);
    mac.finalize().into_bytes().to_vec()
}

/// The `Authorization` header's value for `req`, signed at `amz_date` (`YYYYMMDDTHHMMSSZ`, the
/// request's `x-amz-date`) for `region` and `service`.
pub fn authorization(
    creds: &Credentials,
    req: &Request<'_>,
    amz_date: &str,
    region: &str,
    service: &str,
) -> String {
    let mut headers: Vec<(String, String)> = req
        .headers
        .iter()
        .map(|(k, v)| {
            let value = v.split_whitespace().collect::<Vec<_>>().join(" ");
            (k.to_ascii_lowercase(), value)
        })
        .collect();
    headers.sort();
    let signed: Vec<&str> = headers.iter().map(|(k, _)| k.as_str()).collect();
    let signed = signed.join(";");
    let canonical_headers: String = headers.iter().map(|(k, v)| format!("{k}:{v}\n")).collect();
    let canonical = format!(
        "{}\n{}\n{}\n{}\n{}\n{}",
        req.method,
        uri_encode(req.path, true),
        canonical_query(req.query),
        canonical_headers,
        signed,
        req.payload_sha256
    );
    let date = &amz_date[..amz_date.len().min(8)];
    let scope = format!("{date}/{region}/{service}/aws4_request");
    let to_sign = format!(
        "AWS4-HMAC-SHA256\n{amz_date}\n{scope}\n{}",
        sha256_hex(canonical.as_bytes())
    );
    let mut key = hmac(
        format!("AWS4{}", creds.secret_access_key).as_bytes(),
        date.as_bytes(),
    );
    for part in [region, service, "aws4_request"] {
        key = hmac(&key, part.as_bytes());
    }
    let signature = crate::store::hex(&hmac(&key, to_sign.as_bytes()));
    format!(
        "AWS4-HMAC-SHA256 Credential={}/{scope}, SignedHeaders={signed}, Signature={signature}",
        creds.access_key_id
    )
}

/// `YYYYMMDDTHHMMSSZ` of a time in ms since 1970 UTC.
pub fn amz_date(ms: i64) -> String {
    let t = time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ms) * 1_000_000)
        .unwrap_or(time::OffsetDateTime::UNIX_EPOCH);
    format!(
        "{:04}{:02}{:02}T{:02}{:02}{:02}Z",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example_creds() -> Credentials {
        Credentials {
            access_key_id: "AKIAIOSFODNN7EXAMPLE".into(),
            secret_access_key: "wJalrXUtnFEMI/K7MDENG/bPxRfiCYEXAMPLEKEY".into(),
        }
    }

    fn h(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    /// Amazon's worked example "GET Object": the first 10 bytes of `test.txt` in
    /// `examplebucket` (virtual-hosted style), signed with the documentation's example key.
    #[test]
    fn the_get_object_example_of_the_s3_documentation_signs_as_published() {
        let headers = h(&[
            ("Host", "examplebucket.s3.amazonaws.com"),
            ("Range", "bytes=0-9"),
            ("x-amz-content-sha256", EMPTY_SHA256),
            ("x-amz-date", "20130524T000000Z"),
        ]);
        let req = Request {
            method: "GET",
            path: "/test.txt",
            query: &[],
            headers: &headers,
            payload_sha256: EMPTY_SHA256,
        };
        let auth = authorization(
            &example_creds(),
            &req,
            "20130524T000000Z",
            "us-east-1",
            "s3",
        );
        assert_eq!(
            auth,
            "AWS4-HMAC-SHA256 Credential=AKIAIOSFODNN7EXAMPLE/20130524/us-east-1/s3/aws4_request, \
             SignedHeaders=host;range;x-amz-content-sha256;x-amz-date, \
             Signature=f0e8bdb87c964420e857bd35b5d6ed310bd44f0170aba48dd91039c6036bdb41"
        );
    }

    /// A `GET /` of the documentation's examples with `query`, signed.
    fn bucket_get(query: &[(String, String)]) -> String {
        let headers = h(&[
            ("Host", "examplebucket.s3.amazonaws.com"),
            ("x-amz-content-sha256", EMPTY_SHA256),
            ("x-amz-date", "20130524T000000Z"),
        ]);
        let req = Request {
            method: "GET",
            path: "/",
            query,
            headers: &headers,
            payload_sha256: EMPTY_SHA256,
        };
        authorization(
            &example_creds(),
            &req,
            "20130524T000000Z",
            "us-east-1",
            "s3",
        )
    }

    /// Amazon's worked example "GET Bucket Lifecycle": a query parameter without a value.
    #[test]
    fn a_query_parameter_without_a_value_signs_as_published() {
        let auth = bucket_get(&[("lifecycle".to_string(), String::new())]);
        let want = "Signature=fea454ca298b7da1c68078a5d1bdbfbbe0d65c699e0f91ac7a200a0136783543";
        assert!(auth.ends_with(want), "{auth}");
    }

    /// Amazon's worked example "GET Bucket (List Objects)": `max-keys=2&prefix=J`, the query
    /// sorted by name.
    #[test]
    fn the_list_objects_example_signs_as_published_with_its_query_sorted() {
        let query = vec![
            ("prefix".to_string(), "J".to_string()),
            ("max-keys".to_string(), "2".to_string()),
        ];
        assert_eq!(canonical_query(&query), "max-keys=2&prefix=J");
        let auth = bucket_get(&query);
        let want = "Signature=34b48302e7b5fa45bde8084f4b7868a86f0a534bc59db6670ed5711ef69dc6f7";
        assert!(auth.ends_with(want), "{auth}");
    }

    #[test]
    fn paths_and_query_values_are_encoded_as_sigv4_wants() {
        assert_eq!(uri_encode("a b/c+d~e", true), "a%20b/c%2Bd~e");
        assert_eq!(uri_encode("a/b", false), "a%2Fb");
        assert_eq!(uri_encode("é", true), "%C3%A9");
        assert_eq!(amz_date(1_369_353_600_000), "20130524T000000Z");
    }

    #[test]
    fn credentials_never_print_the_secret() {
        let text = format!("{:?}", example_creds());
        assert!(text.contains("AKIAIOSFODNN7EXAMPLE"), "{text}");
        assert!(!text.contains("EXAMPLEKEY"), "{text}");
    }
}
