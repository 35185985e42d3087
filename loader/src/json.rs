//! JSON as the loader reads it: objects keep every key in file order,
//! duplicates included, so that a header, an index or a config naming the
//! same key twice is refused instead of silently keeping the last value (what
//! `serde_json::Value` does). Depth is bounded by serde_json's recursion
//! limit (128), so hostile nesting is an error, not a stack overflow.

use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use serde_json::Value;
use std::fmt;
use std::io::Read;
use std::path::Path;

/// A JSON value whose objects are lists of `(key, value)` in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum Json {
    Object(Vec<(String, Json)>),
    Array(Vec<Json>),
    /// Null, a boolean, a number or a string.
    Scalar(Value),
}

impl Json {
    pub fn parse(bytes: &[u8]) -> Result<Json, serde_json::Error> {
        serde_json::from_slice(bytes)
    }

    /// The first key that appears twice in this object (not nested ones).
    pub fn duplicate_key(&self) -> Option<&str> {
        let Json::Object(entries) = self else {
            return None;
        };
        let mut seen = std::collections::HashSet::with_capacity(entries.len());
        entries
            .iter()
            .find(|(k, _)| !seen.insert(k.as_str()))
            .map(|(k, _)| k.as_str())
    }

    /// The first key that appears twice in any object, outermost first.
    pub fn duplicate_key_anywhere(&self) -> Option<&str> {
        if let Some(k) = self.duplicate_key() {
            return Some(k);
        }
        match self {
            Json::Object(entries) => entries.iter().find_map(|(_, v)| v.duplicate_key_anywhere()),
            Json::Array(items) => items.iter().find_map(Json::duplicate_key_anywhere),
            Json::Scalar(_) => None,
        }
    }

    /// The same value as `serde_json` would parse it (a repeated key keeps its
    /// last value).
    pub fn into_value(self) -> Value {
        match self {
            Json::Object(entries) => Value::Object(
                entries
                    .into_iter()
                    .map(|(k, v)| (k, v.into_value()))
                    .collect(),
            ),
            Json::Array(items) => Value::Array(items.into_iter().map(Json::into_value).collect()),
            Json::Scalar(v) => v,
        }
    }
}

impl<'de> Deserialize<'de> for Json {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Json, D::Error> {
        d.deserialize_any(JsonVisitor)
    }
}

struct JsonVisitor;

impl<'de> Visitor<'de> for JsonVisitor {
    type Value = Json;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("any JSON value")
    }

    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Json, E> {
        Ok(Json::Scalar(Value::Bool(v)))
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Json, E> {
        Ok(Json::Scalar(Value::from(v)))
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Json, E> {
        Ok(Json::Scalar(Value::from(v)))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Json, E> {
        // serde_json never yields a non-finite number; `Null` would be its value.
        Ok(Json::Scalar(
            serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number),
        ))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Json, E> {
        Ok(Json::Scalar(Value::String(v.to_string())))
    }

    fn visit_string<E: de::Error>(self, v: String) -> Result<Json, E> {
        Ok(Json::Scalar(Value::String(v)))
    }

    fn visit_unit<E: de::Error>(self) -> Result<Json, E> {
        Ok(Json::Scalar(Value::Null))
    }

    fn visit_none<E: de::Error>(self) -> Result<Json, E> {
        Ok(Json::Scalar(Value::Null))
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Json, D::Error> {
        Json::deserialize(d)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Json, A::Error> {
        let mut items = Vec::new();
        while let Some(v) = seq.next_element()? {
            items.push(v);
        }
        Ok(Json::Array(items))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Json, A::Error> {
        let mut entries = Vec::new();
        while let Some((k, v)) = map.next_entry::<String, Json>()? {
            entries.push((k, v));
        }
        Ok(Json::Object(entries))
    }
}

/// Reads a small text file (a config, an index) of at most `limit` bytes,
/// refusing a larger one before reading it (and reading no more than
/// `limit + 1` bytes of a file whose size the file system does not know,
/// such as a pipe).
pub fn read_text_limited(path: &Path, limit: u64) -> Result<String, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let len = file
        .metadata()
        .map_err(|e| format!("cannot read: {e}"))?
        .len();
    if len > limit {
        return Err(format!(
            "cannot read: the file is {len} bytes, over the {limit}-byte limit"
        ));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > limit {
        return Err(format!(
            "cannot read: the file holds more than the {limit}-byte limit"
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        format!(
            "cannot read: not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicates_are_kept_and_found() {
        let j = Json::parse(br#"{"a": 1, "b": {"x": [1, {"y": 2, "y": 3}]}, "a": 2}"#).unwrap();
        assert_eq!(j.duplicate_key(), Some("a"));
        assert_eq!(j.duplicate_key_anywhere(), Some("a"));
        let v = j.into_value();
        assert_eq!(v["a"], 2);
        let j = Json::parse(br#"{"b": {"x": [1, {"y": 2, "y": 3}]}}"#).unwrap();
        assert_eq!(j.duplicate_key(), None);
        assert_eq!(j.duplicate_key_anywhere(), Some("y"));
        let text = r#"{"a": [1, -2, 3.5, "s", null, true, {}], "b": 18446744073709551615}"#;
        assert_eq!(
            Json::parse(text.as_bytes()).unwrap().into_value(),
            serde_json::from_str::<Value>(text).unwrap()
        );
    }

    #[test]
    fn deep_nesting_is_an_error() {
        let deep = "[".repeat(100_000);
        assert!(Json::parse(deep.as_bytes()).is_err());
    }
}
