//! The safetensors header shape that checkpoints, optimiser state and datasets share: exactly one
//! metadata entry, keyed by the file format's name, whose value is a JSON document.
//!
//! One entry keeps the bytes deterministic: safetensors writes its metadata map in hash order, so a
//! map with more keys would make identical files differ byte for byte.

use std::collections::HashMap;

/// The metadata map of a file of format `format` carrying `payload`.
pub fn metadata(format: &str, payload: &serde_json::Value) -> HashMap<String, String> {
    HashMap::from([(format.to_string(), payload.to_string())])
}

/// A parsed header: its length in bytes (the data start at `8 + header_len`), the safetensors
/// metadata (tensor offsets) and the format's JSON payload.
pub struct Header {
    pub header_len: usize,
    pub meta: safetensors::tensor::Metadata,
    pub payload: serde_json::Value,
}

/// Reads the header of `bytes` and the payload of its `format` entry; the error says what is wrong,
/// for the caller to attach its path to.
pub fn read_header(bytes: &[u8], format: &str) -> Result<Header, String> {
    let (header_len, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let entry = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(format))
        .ok_or_else(|| format!("no '{format}' entry in the header"))?;
    let payload = serde_json::from_str(entry).map_err(|e| format!("{format}: {e}"))?;
    Ok(Header {
        header_len,
        meta,
        payload,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::{Dtype, TensorView};

    #[test]
    fn a_payload_survives_the_round_trip_and_a_foreign_file_is_named() {
        let raw = [0u8; 8];
        let view = TensorView::new(Dtype::F32, vec![2], &raw).unwrap();
        let payload = serde_json::json!({ "step": 7 });
        let bytes = safetensors::serialize([("t", view)], Some(metadata("fmt", &payload))).unwrap();
        let header = read_header(&bytes, "fmt").unwrap();
        assert_eq!(header.payload, payload);
        assert_eq!(header.meta.tensors()["t"].data_offsets, (0, 8));
        let err = read_header(&bytes, "other").err().unwrap();
        assert!(err.contains("no 'other' entry"), "{err}");
        assert!(read_header(b"not a file", "fmt").is_err());
    }
}
