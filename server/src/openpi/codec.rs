//! openpi's wire format: msgpack maps in which numpy arrays travel as
//! `{"__ndarray__": true, "data": <bytes>, "dtype": "<f4", "shape": [..]}`
//! (`openpi_client.msgpack_numpy`). Python's msgpack writes those keys as
//! bytes and the observation's own keys as strings, so both are read here.

use rmpv::{Value, ValueRef};
use rth_models::image_input::MAX_FRAME_SIDE;

use crate::error::ServeError;
use crate::validation::{FrameInput, Mode, MAX_PERIOD};

/// Deeper nesting than any observation needs is refused before it can cost stack.
const MAX_DEPTH: usize = 16;

/// Which observation keys hold the frame and the instruction. A key may name a
/// nested entry with `/` (`images/cam_high`); a flat key with a `/` in it
/// (`observation/image`, openpi's examples) is found first.
#[derive(Debug, Clone)]
pub struct ObservationKeys {
    /// Tried in order; the first present one is the frame.
    pub image: Vec<String>,
    pub prompt: String,
    /// Tried in order; the first present one is the robot state (optional).
    pub state: Vec<String>,
}

/// One observation, checked.
#[derive(Debug)]
pub struct Observation {
    pub prompt: String,
    pub frame: FrameInput,
    pub session_id: Option<String>,
    pub episode_id: String,
    pub mode: Option<Mode>,
    /// Empty when the observation has none.
    pub state: Vec<f32>,
}

fn key_text<'a>(key: &'a ValueRef<'a>) -> Option<&'a str> {
    match key {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn entry<'a>(map: &'a [(ValueRef<'a>, ValueRef<'a>)], name: &str) -> Option<&'a ValueRef<'a>> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(name))
        .map(|(_, v)| v)
}

/// `name` in `map`, as a flat key or as a path of nested maps.
fn lookup<'a>(map: &'a [(ValueRef<'a>, ValueRef<'a>)], name: &str) -> Option<&'a ValueRef<'a>> {
    if let Some(v) = entry(map, name) {
        return Some(v);
    }
    let (head, rest) = name.split_once('/')?;
    match entry(map, head)? {
        ValueRef::Map(inner) => lookup(inner, rest),
        _ => None,
    }
}

/// A numpy array as openpi packs it.
struct NdArray<'a> {
    dtype: &'a str,
    shape: Vec<usize>,
    data: &'a [u8],
}

fn ndarray<'a>(field: &str, value: &'a ValueRef<'a>) -> Result<Option<NdArray<'a>>, String> {
    let ValueRef::Map(map) = value else {
        return Ok(None);
    };
    if !matches!(entry(map, "__ndarray__"), Some(ValueRef::Boolean(true))) {
        return Ok(None);
    }
    let dtype = entry(map, "dtype")
        .and_then(key_text)
        .ok_or_else(|| format!("{field}: the array has no dtype string"))?;
    let data = match entry(map, "data") {
        Some(ValueRef::Binary(b)) => *b,
        _ => return Err(format!("{field}: the array has no data bytes")),
    };
    let shape = match entry(map, "shape") {
        Some(ValueRef::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| format!("{field}: the array's shape must be whole numbers"))?,
        _ => return Err(format!("{field}: the array has no shape")),
    };
    Ok(Some(NdArray { dtype, shape, data }))
}

/// An image: a uint8 array, HWC or CHW with 3 channels, or encoded PNG/JPEG bytes.
fn frame(field: &str, value: &ValueRef<'_>) -> Result<FrameInput, String> {
    if let ValueRef::Binary(bytes) = value {
        return Ok(FrameInput::Encoded(bytes.to_vec()));
    }
    let Some(array) = ndarray(field, value)? else {
        return Err(format!(
            "{field}: expected a uint8 image array (msgpack_numpy) or PNG/JPEG bytes"
        ));
    };
    if !matches!(array.dtype, "|u1" | "u1" | "uint8") {
        return Err(format!(
            "{field}: dtype {} is not accepted; send uint8 pixels (0..255)",
            array.dtype
        ));
    }
    let (height, width, channels_first) = match array.shape[..] {
        [h, w, 3] => (h, w, false),
        [3, h, w] => (h, w, true),
        _ => {
            return Err(format!(
                "{field}: shape {:?} is not an RGB image; send [height, width, 3] or [3, height, width]",
                array.shape
            ))
        }
    };
    // Checked here too, before the sides are narrowed to u32.
    let max = MAX_FRAME_SIDE as usize;
    if height == 0 || width == 0 || height > max || width > max {
        return Err(format!(
            "{field}: {width}x{height} is outside 1..={max} pixels a side"
        ));
    }
    if array.data.len() != height * width * 3 {
        return Err(format!(
            "{field}: {} data bytes do not fill shape {:?}",
            array.data.len(),
            array.shape
        ));
    }
    let data = if channels_first {
        let plane = height * width;
        (0..plane)
            .flat_map(|i| (0..3).map(move |c| array.data[c * plane + i]))
            .collect()
    } else {
        array.data.to_vec()
    };
    Ok(FrameInput::Raw {
        data,
        width: width as u32,
        height: height as u32,
    })
}

/// Most robot state values read from one observation.
const MAX_STATE_VALUES: usize = 64;

/// A robot state: a 1-D float32 or float64 array (`msgpack_numpy`), or a
/// msgpack list of numbers.
fn state(field: &str, value: &ValueRef<'_>) -> Result<Vec<f32>, String> {
    if let ValueRef::Array(items) = value {
        if items.len() > MAX_STATE_VALUES {
            return Err(format!("{field}: more than {MAX_STATE_VALUES} values"));
        }
        return items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                match v {
                    ValueRef::F32(x) => Some(*x),
                    ValueRef::F64(x) => Some(*x as f32),
                    ValueRef::Integer(n) => n.as_f64().map(|x| x as f32),
                    _ => None,
                }
                .ok_or_else(|| format!("{field}: value {i} is not a number"))
            })
            .collect();
    }
    let Some(array) = ndarray(field, value)? else {
        return Err(format!(
            "{field}: expected a float array (msgpack_numpy) or a list of numbers"
        ));
    };
    let width = match array.dtype {
        "<f4" | "float32" => 4,
        "<f8" | "float64" => 8,
        other => {
            return Err(format!(
                "{field}: dtype {other} is not accepted; send float32 or float64"
            ))
        }
    };
    let n = match array.shape[..] {
        [n] | [1, n] => n,
        _ => return Err(format!("{field}: shape {:?} is not a vector", array.shape)),
    };
    if n > MAX_STATE_VALUES {
        return Err(format!("{field}: more than {MAX_STATE_VALUES} values"));
    }
    if array.data.len() != n * width {
        return Err(format!(
            "{field}: {} data bytes do not fill shape {:?}",
            array.data.len(),
            array.shape
        ));
    }
    Ok(array
        .data
        .chunks_exact(width)
        .map(|b| match b.try_into() {
            Ok(four) => f32::from_le_bytes(four),
            Err(_) => f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
        })
        .collect())
}

fn text(field: &str, value: &ValueRef<'_>) -> Result<String, String> {
    match value {
        ValueRef::String(s) => s
            .as_str()
            .map(String::from)
            .ok_or_else(|| format!("{field}: is not valid UTF-8")),
        // A numpy string scalar or bytes, as some runtimes send the prompt.
        ValueRef::Binary(b) => {
            String::from_utf8(b.to_vec()).map_err(|_| format!("{field}: is not valid UTF-8"))
        }
        _ => Err(format!("{field}: expected a string")),
    }
}

fn invalid(message: String) -> ServeError {
    ServeError::invalid("observation", message)
}

/// Decodes and checks one observation message.
pub fn parse_observation(bytes: &[u8], keys: &ObservationKeys) -> Result<Observation, ServeError> {
    let mut reader = bytes;
    let value = rmpv::decode::read_value_ref_with_max_depth(&mut reader, MAX_DEPTH)
        .map_err(|e| invalid(format!("is not a msgpack value: {e}")))?;
    if !reader.is_empty() {
        return Err(invalid(format!(
            "{} bytes follow the msgpack value",
            reader.len()
        )));
    }
    let ValueRef::Map(map) = &value else {
        return Err(invalid(
            "must be a msgpack map (a dict of named entries)".into(),
        ));
    };
    let prompt = lookup(map, &keys.prompt)
        .ok_or_else(|| invalid(format!("{} is missing (the task instruction)", keys.prompt)))?;
    let prompt = text(&keys.prompt, prompt).map_err(invalid)?;
    let (image_key, image) = keys
        .image
        .iter()
        .find_map(|k| lookup(map, k).map(|v| (k, v)))
        .ok_or_else(|| invalid(format!("no image under {}", keys.image.join(" or "))))?;
    let frame = frame(image_key, image).map_err(invalid)?;
    let state = match keys
        .state
        .iter()
        .find_map(|k| lookup(map, k).map(|v| (k, v)))
    {
        Some((key, value)) => state(key, value).map_err(invalid)?,
        None => vec![],
    };
    let optional_text = |name: &str| -> Result<Option<String>, ServeError> {
        entry(map, name)
            .map(|v| text(name, v).map_err(invalid))
            .transpose()
    };
    let mode = match optional_text("mode")? {
        None => None,
        Some(name) => {
            let period = match entry(map, "period") {
                None => 0,
                Some(p) => p
                    .as_u64()
                    .ok_or_else(|| invalid(format!("period: must be 1..={MAX_PERIOD}")))?,
            };
            Some(Mode::parse(&name, period)?)
        }
    };
    Ok(Observation {
        prompt,
        frame,
        session_id: optional_text("session_id")?,
        episode_id: optional_text("episode_id")?.unwrap_or_default(),
        mode,
        state,
    })
}

/// A float32 array as `msgpack_numpy` unpacks it (its keys are bytes).
pub fn f32_array(values: &[f32], shape: &[usize]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> ObservationKeys {
        ObservationKeys {
            image: vec!["observation/image".into(), "images/cam_high".into()],
            prompt: "prompt".into(),
            state: vec!["observation/state".into()],
        }
    }

    /// An array packed the way Python's msgpack packs numpy (bytes keys).
    fn u8_array(data: Vec<u8>, shape: &[u64], dtype: &str) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    fn observation(entries: Vec<(&str, Value)>) -> Result<Observation, ServeError> {
        parse_observation(&encode(&map(entries)), &keys())
    }

    fn error(entries: Vec<(&str, Value)>) -> String {
        observation(entries).unwrap_err().to_string()
    }

    #[test]
    fn an_hwc_image_and_prompt_make_an_observation() {
        let obs = observation(vec![
            (
                "observation/image",
                u8_array(vec![7; 2 * 4 * 3], &[2, 4, 3], "|u1"),
            ),
            ("observation/state", f32_array(&[0.5, -1.0, 2.0], &[3])),
            ("prompt", Value::from("pick the red cube")),
            ("episode_id", Value::from("ep-1")),
        ])
        .unwrap();
        assert_eq!(obs.prompt, "pick the red cube");
        assert_eq!(obs.state, [0.5, -1.0, 2.0]);
        assert_eq!(obs.episode_id, "ep-1");
        assert!(obs.session_id.is_none() && obs.mode.is_none());
        match obs.frame {
            FrameInput::Raw {
                data,
                width,
                height,
            } => assert_eq!((data.len(), width, height), (24, 4, 2)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn chw_images_are_transposed_and_nested_keys_are_found() {
        // Channel planes 0, 1, 2 become interleaved RGB triples.
        let planes: Vec<u8> = [vec![0u8; 4], vec![1; 4], vec![2; 4]].concat();
        let obs = observation(vec![
            (
                "images",
                map(vec![("cam_high", u8_array(planes, &[3, 2, 2], "|u1"))]),
            ),
            (
                "prompt",
                Value::Binary(b"knock the blue cylinder over".to_vec()),
            ),
            ("mode", Value::from("flat")),
        ])
        .unwrap();
        assert_eq!(obs.mode, Some(Mode::Flat));
        let FrameInput::Raw { data, .. } = obs.frame else {
            panic!("not raw")
        };
        assert_eq!(&data[..6], &[0, 1, 2, 0, 1, 2]);
    }

    #[test]
    fn bad_observations_name_what_is_wrong() {
        let image = || u8_array(vec![0; 12], &[2, 2, 3], "|u1");
        let prompt = || Value::from("pick the red cube");
        assert!(error(vec![("observation/image", image())]).contains("prompt is missing"));
        assert!(error(vec![("prompt", prompt())]).contains("observation/image"));
        let float = u8_array(vec![0; 48], &[2, 2, 3], "<f4");
        assert!(error(vec![("observation/image", float), ("prompt", prompt())]).contains("<f4"));
        let short = u8_array(vec![0; 5], &[2, 2, 3], "|u1");
        assert!(error(vec![("observation/image", short), ("prompt", prompt())]).contains("fill"));
        let gray = u8_array(vec![0; 4], &[2, 2], "|u1");
        assert!(error(vec![("observation/image", gray), ("prompt", prompt())]).contains("RGB"));
        let huge = u8_array(vec![], &[100_000, 1, 3], "|u1");
        assert!(error(vec![("observation/image", huge), ("prompt", prompt())]).contains("4096"));
        assert!(error(vec![
            ("observation/image", image()),
            ("prompt", Value::from(3))
        ])
        .contains("expected a string"));
        assert!(error(vec![
            ("observation/image", image()),
            ("prompt", prompt()),
            ("mode", Value::from("turbo"))
        ])
        .contains("mode"));
    }

    #[test]
    fn a_state_comes_as_a_float_array_or_a_list_and_is_optional() {
        let image = || {
            (
                "observation/image",
                u8_array(vec![0; 12], &[2, 2, 3], "|u1"),
            )
        };
        let prompt = || ("prompt", Value::from("pick the red cube"));
        let with =
            |state: Value| observation(vec![image(), prompt(), ("observation/state", state)]);
        let f64s: Vec<u8> = [0.25f64, -1.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(
            with(u8_array(f64s, &[1, 2], "<f8")).unwrap().state,
            [0.25, -1.0]
        );
        let list = Value::Array(vec![Value::from(1), Value::F64(0.5), Value::F32(-2.0)]);
        assert_eq!(with(list).unwrap().state, [1.0, 0.5, -2.0]);
        assert!(observation(vec![image(), prompt()])
            .unwrap()
            .state
            .is_empty());

        let message = |state| with(state).unwrap_err().to_string();
        assert!(message(u8_array(vec![0; 3], &[3], "|u1")).contains("float32 or float64"));
        assert!(message(u8_array(vec![0; 16], &[2, 2], "<f4")).contains("not a vector"));
        assert!(message(u8_array(vec![0; 6], &[2], "<f4")).contains("fill"));
        assert!(message(Value::Array(vec![Value::from("x")])).contains("value 0 is not a number"));
        assert!(message(Value::Array(vec![Value::from(0); 65])).contains("more than 64"));
        assert!(message(Value::from("0,1")).contains("list of numbers"));
    }

    #[test]
    fn malformed_msgpack_is_refused_without_panicking() {
        let k = keys();
        for bytes in [
            &b""[..],
            &[0xc1],
            &[0x93, 0x01],
            &[0xdd, 0xff, 0xff, 0xff, 0xff],
            &[0x01, 0x02],
        ] {
            let err = parse_observation(bytes, &k).unwrap_err().to_string();
            assert!(err.starts_with("observation:"), "{err}");
        }
        // Nesting deeper than an observation needs.
        let deep: Vec<u8> = std::iter::repeat_n(0x91, 10_000).chain([0x01]).collect();
        assert!(parse_observation(&deep, &k).is_err());
        let not_a_map = encode(&Value::from("hello"));
        assert!(parse_observation(&not_a_map, &k)
            .unwrap_err()
            .to_string()
            .contains("map"));
    }

    #[test]
    fn replies_round_trip_as_float32_arrays() {
        let encoded = encode(&map(vec![("actions", f32_array(&[0.5, -1.0], &[1, 2]))]));
        let mut reader = &encoded[..];
        let value = rmpv::decode::read_value_ref(&mut reader).unwrap();
        let ValueRef::Map(m) = &value else { panic!() };
        let array = ndarray("actions", entry(m, "actions").unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(array.dtype, "<f4");
        assert_eq!(array.shape, vec![1, 2]);
        assert_eq!(&array.data[..4], &0.5f32.to_le_bytes());
    }
}
