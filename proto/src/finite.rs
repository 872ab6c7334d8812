//! A mark's `data` read from either encoding as a JSON value whose every number is finite.
//! MessagePack carries NaN and infinities, which JSON (and so the recording) cannot hold:
//! `serde_json::Value` would quietly make them `null`; here they are refused, naming where.

use std::fmt;

use serde::Deserializer;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Number, Value};

/// Longest piece of a client's map key shown in a path.
const KEY_SHOWN: usize = 32;

/// `#[serde(deserialize_with)]` for `data: Option<Value>`: `null` is `None`.
pub(crate) fn optional_data<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Value>, D::Error> {
    let value = Finite { path: "mark data" }.deserialize(d)?;
    Ok((!value.is_null()).then_some(value))
}

/// A JSON value at `path` (for the error).
struct Finite<'a> {
    path: &'a str,
}

impl<'de> DeserializeSeed<'de> for Finite<'_> {
    type Value = Value;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Finite<'_> {
    type Value = Value;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "a JSON value for {}", self.path)
    }

    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }

    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Value, E> {
        Number::from_f64(v).map(Value::Number).ok_or_else(|| {
            E::custom(format!("{} is {v}, not a finite number (JSON has no NaN or infinity)", self.path))
        })
    }

    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }

    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }

    fn visit_none<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }

    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Value, D::Error> {
        self.deserialize(d)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut items = Vec::new();
        loop {
            let path = format!("{}[{}]", self.path, items.len());
            match seq.next_element_seed(Finite { path: &path })? {
                Some(item) => items.push(item),
                None => return Ok(Value::Array(items)),
            }
        }
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut entries = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            let shown: String = key.chars().take(KEY_SHOWN).flat_map(char::escape_debug).collect();
            let path = format!("{}.{shown}", self.path);
            let value = map.next_value_seed(Finite { path: &path })?;
            entries.insert(key, value);
        }
        Ok(Value::Object(entries))
    }
}

#[cfg(test)]
mod tests {
    use crate::{ClientMessage, Encoding, WireFrame, decode};

    /// A mark in MessagePack whose data is `{"score": [1.0, value]}`.
    fn mark_with(value: f64) -> WireFrame {
        #[derive(serde::Serialize)]
        struct Raw {
            #[serde(rename = "type")]
            kind: &'static str,
            label: &'static str,
            data: std::collections::BTreeMap<&'static str, Vec<f64>>,
        }
        let data = [("score", vec![1.0, value])].into_iter().collect();
        WireFrame::Binary(rmp_serde::to_vec_named(&Raw { kind: "mark", label: "q1", data }).unwrap())
    }

    #[test]
    fn a_messagepack_nan_or_infinity_in_mark_data_is_refused_by_where_it_is() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let err = decode::<ClientMessage>(&mark_with(bad), Encoding::MessagePack).unwrap_err().to_string();
            assert!(err.contains("mark data.score[1]") && err.contains("not a finite number"), "{bad}: {err}");
        }
        let Ok(ClientMessage::Mark(mark)) = decode::<ClientMessage>(&mark_with(2.5), Encoding::MessagePack) else {
            panic!("a finite mark decodes")
        };
        assert_eq!(mark.data, Some(serde_json::json!({ "score": [1.0, 2.5] })));
        let json = r#"{"type":"mark","label":"q","data":null}"#;
        let Ok(ClientMessage::Mark(mark)) = decode::<ClientMessage>(&WireFrame::Text(json.into()), Encoding::Json)
        else {
            panic!("null data is no data")
        };
        assert_eq!(mark.data, None);
    }
}
