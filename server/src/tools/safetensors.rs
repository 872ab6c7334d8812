//! A minimal writer for the safetensors format (an 8-byte header length, a JSON header, then raw
//! little-endian tensor bytes), enough to hand tensors to the Python trainer.

use std::io::Write;

/// A tensor to write: name, shape and little-endian bytes of the given dtype.
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct TensorData<'a> {
    /// Name in the file.
    pub name: &'a str,
    /// `"F32"` or `"I32"`.
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    /// Values, 4 bytes each.
    pub values: TensorValues<'a>,
}

/// The values of a tensor.
pub enum TensorValues<'a> {
    /// 32-bit floats.
    F32(&'a [f32]),
    /// 32-bit integers.
    I32(&'a [i32]),
}

impl TensorValues<'_> {
    fn byte_len(&self) -> usize {
        match self {
            Self::F32(v) => v.len() * 4,
            Self::I32(v) => v.len() * 4,
        }
    }
}

/// Writes tensors in the given order (deterministically: same input, same bytes).
pub fn write(out: &mut impl Write, tensors: &[TensorData]) -> std::io::Result<()> {
    let mut header = String::from("{");
    let mut offset = 0;
    for (i, t) in tensors.iter().enumerate() {
        let end = offset + t.values.byte_len();
        let shape: Vec<String> = t.shape.iter().map(ToString::to_string).collect();
        if i > 0 {
            header.push(',');
        }
        header += &format!(
            "\"{}\":{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
            t.name,
            t.dtype,
            shape.join(","),
            offset,
            end
        );
        offset = end;
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    out.write_all(&(header.len() as u64).to_le_bytes())?;
    out.write_all(header.as_bytes())?;
    for t in tensors {
        match &t.values {
            TensorValues::F32(v) => write_le(out, v, |x| x.to_le_bytes())?,
            TensorValues::I32(v) => write_le(out, v, |x| x.to_le_bytes())?,
        }
    }
    Ok(())
}

/// Writes 4-byte values little-endian, a chunk at a time.
fn write_le<T: Copy>(out: &mut impl Write, values: &[T], to_bytes: impl Fn(T) -> [u8; 4]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(1 << 20);
    for chunk in values.chunks(1 << 18) {
        bytes.clear();
        bytes.extend(chunk.iter().flat_map(|x| to_bytes(*x)));
        out.write_all(&bytes)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn header_is_padded_json_with_offsets() {
        let mut out = Vec::new();
        let a = [1.0f32, 2.0];
        let b = [7i32];
        super::write(
            &mut out,
            &[
                super::TensorData { name: "a", dtype: "F32", shape: vec![2], values: super::TensorValues::F32(&a) },
                super::TensorData { name: "b", dtype: "I32", shape: vec![1, 1], values: super::TensorValues::I32(&b) },
            ],
        )
        .unwrap();
        let n = u64::from_le_bytes(out[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
        let header = std::str::from_utf8(&out[8..8 + n]).unwrap().trim_end();
        assert_eq!(
            header,
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"I32","shape":[1,1],"data_offsets":[8,12]}}"#
        );
        assert_eq!(&out[8 + n + 8..], &7i32.to_le_bytes());
    }
}
