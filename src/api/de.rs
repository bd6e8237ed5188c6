//! Reading request JSON as its schema says: an integer is any JSON number with no fraction
//! (`674` and `674.0` alike, as JSON Schema counts them), not only the ones written without a
//! point.

use serde::Deserialize;
use serde::de::{Deserializer, Error};

/// The integer a JSON number stands for, when it stands for one within `i64`.
pub fn integral(v: &serde_json::Number) -> Option<i64> {
    if let Some(i) = v.as_i64() {
        return Some(i);
    }
    let f = v.as_f64()?;
    // 2^63 is the first float beyond i64
    const TWO_POW_63: f64 = 9_223_372_036_854_775_808.0;
    (f.fract() == 0.0 && (-TWO_POW_63..TWO_POW_63).contains(&f)).then_some(f as i64)
}

/// An `i64` field.
pub fn int<'de, D: Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
    let n = serde_json::Number::deserialize(d)?;
    integral(&n).ok_or_else(|| D::Error::custom(format!("expected an integer, found {n}")))
}

/// An optional `i64` field (`null` or absent: `None`).
pub fn opt_int<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    match Option::<serde_json::Number>::deserialize(d)? {
        None => Ok(None),
        Some(n) => integral(&n)
            .map(Some)
            .ok_or_else(|| D::Error::custom(format!("expected an integer, found {n}"))),
    }
}

/// Every number of `v` that is integral written as an integer (`2.0` as `2`), for parameters
/// read later by code that asks for integers.
pub fn integers_as_integers(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Number(n) if n.as_i64().is_none() && n.as_u64().is_none() => {
            if let Some(i) = integral(n) {
                *v = serde_json::Value::from(i);
            }
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(integers_as_integers),
        serde_json::Value::Object(m) => m.values_mut().for_each(integers_as_integers),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Deserialize)]
    struct T {
        #[serde(deserialize_with = "int")]
        n: i64,
        #[serde(default, deserialize_with = "opt_int")]
        m: Option<i64>,
    }

    #[test]
    fn integral_numbers_are_integers_whatever_their_spelling() {
        let t: T = serde_json::from_str(r#"{"n": 674.0, "m": -3e2}"#).unwrap();
        assert_eq!((t.n, t.m), (674, Some(-300)));
        let t: T = serde_json::from_str(r#"{"n": 5}"#).unwrap();
        assert_eq!((t.n, t.m), (5, None));
        assert!(serde_json::from_str::<T>(r#"{"n": 1.5}"#).is_err());
        assert!(serde_json::from_str::<T>(r#"{"n": 1e19}"#).is_err());
        let mut v = serde_json::json!({"a": [2.0, 2.5], "b": 7.0});
        integers_as_integers(&mut v);
        assert_eq!(v.to_string(), r#"{"a":[2,2.5],"b":7}"#);
    }
}
