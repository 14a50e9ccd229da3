//! The text tokenizer (`tokenizer.json`, loaded with the `tokenizers` crate):
//! a lower-cased word-level vocabulary for prompts, tasks and motions, special
//! tokens, and one dedicated token per action bin.

use serde_json::json;
use tokenizers::Tokenizer;

use crate::error::{ModelError, Result};
use crate::motion::MOTION_WORDS;

pub const PAD: &str = "<pad>";
pub const BOS: &str = "<bos>";
pub const EOS: &str = "<eos>";
pub const UNK: &str = "<unk>";

pub fn action_token(bin: u32) -> String {
    format!("<act_{bin}>")
}

/// Words of the prompts and of everyday tabletop tasks; anything else is `<unk>`.
const BASE_WORDS: &[&str] = &[
    "q",
    "a",
    ":",
    "?",
    ",",
    ".",
    "what",
    "skill",
    "action",
    "should",
    "the",
    "robot",
    "do",
    "to",
    "with",
    "current",
    "pick",
    "place",
    "put",
    "push",
    "pull",
    "knock",
    "lift",
    "grasp",
    "grab",
    "drop",
    "stack",
    "slide",
    "over",
    "in",
    "into",
    "on",
    "onto",
    "near",
    "next",
    "of",
    "from",
    "then",
    "it",
    "an",
    "red",
    "green",
    "blue",
    "yellow",
    "orange",
    "purple",
    "black",
    "white",
    "gray",
    "cube",
    "block",
    "cylinder",
    "sphere",
    "ball",
    "bowl",
    "plate",
    "cup",
    "can",
    "bottle",
    "drawer",
    "lid",
    "jar",
    "napkin",
    "dispenser",
    "pistachio",
    "oatmeal",
    "packet",
    "cereal",
    "table",
    "top",
    "front",
    "behind",
    "center",
    "corner",
    "small",
    "large",
    "big",
    "object",
    "all",
    "together",
    "apart",
    "away",
    "back",
    "side",
    "0",
    "1",
    "2",
    "3",
    "4",
    "5",
    "6",
    "7",
    "8",
    "9",
];

/// Builds the `tokenizer.json` document: ids 0..4 special, then the action
/// tokens, then the words.
pub fn build_tokenizer_json(bins: u32) -> String {
    let mut vocab = serde_json::Map::new();
    let mut added = Vec::new();
    let mut next: u32 = 0;
    let mut special =
        |name: String, vocab: &mut serde_json::Map<String, serde_json::Value>, next: &mut u32| {
            vocab.insert(name.clone(), json!(*next));
            added.push(json!({"id": *next, "content": name, "single_word": false,
            "lstrip": false, "rstrip": false, "normalized": false, "special": true}));
            *next += 1;
        };
    for s in [PAD, BOS, EOS, UNK] {
        special(s.to_string(), &mut vocab, &mut next);
    }
    for bin in 0..bins {
        special(action_token(bin), &mut vocab, &mut next);
    }
    for w in BASE_WORDS.iter().chain(MOTION_WORDS) {
        if !vocab.contains_key(*w) {
            vocab.insert(w.to_string(), json!(next));
            next += 1;
        }
    }
    let doc = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": UNK},
    });
    serde_json::to_string_pretty(&doc).expect("tokenizer json serializes")
}

/// The loaded tokenizer plus the ids the model and decoder need.
#[derive(Clone)]
pub struct PolicyTokenizer {
    inner: Tokenizer,
    pub pad: u32,
    pub bos: u32,
    pub eos: u32,
    pub unk: u32,
    /// Id of `<act_0>`; bin `b` is `action_base + b`.
    pub action_base: u32,
    pub bins: u32,
    /// Ids of the words a motion phrase may contain.
    pub motion_word_ids: Vec<u32>,
}

impl PolicyTokenizer {
    pub fn from_bytes(bytes: &[u8], bins: u32) -> Result<Self> {
        let inner = Tokenizer::from_bytes(bytes)
            .map_err(|e| ModelError::Tokenizer(format!("tokenizer.json does not parse: {e}")))?;
        let id = |t: &str| {
            inner
                .token_to_id(t)
                .ok_or_else(|| ModelError::Tokenizer(format!("tokenizer.json has no token {t:?}")))
        };
        let action_base = id(&action_token(0))?;
        for bin in 1..bins {
            if id(&action_token(bin))? != action_base + bin {
                return Err(ModelError::Tokenizer(format!(
                    "action tokens must have consecutive ids: {} is not {}",
                    action_token(bin),
                    action_base + bin
                )));
            }
        }
        let motion_word_ids = MOTION_WORDS.iter().map(|w| id(w)).collect::<Result<_>>()?;
        Ok(Self {
            pad: id(PAD)?,
            bos: id(BOS)?,
            eos: id(EOS)?,
            unk: id(UNK)?,
            action_base,
            bins,
            motion_word_ids,
            inner,
        })
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn to_json(&self) -> Result<String> {
        self.inner
            .to_string(true)
            .map_err(|e| ModelError::Tokenizer(e.to_string()))
    }

    /// Token ids of a text, without special tokens.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| ModelError::Tokenizer(format!("cannot encode text: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Text of generated word tokens; special and action tokens are dropped.
    pub fn decode_words(&self, ids: &[u32]) -> Result<String> {
        self.inner
            .decode(ids, true)
            .map_err(|e| ModelError::Tokenizer(format!("cannot decode tokens: {e}")))
    }

    pub fn is_action_token(&self, id: u32) -> bool {
        (self.action_base..self.action_base + self.bins).contains(&id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::LanguageMotion;

    fn tok() -> PolicyTokenizer {
        PolicyTokenizer::from_bytes(build_tokenizer_json(256).as_bytes(), 256).unwrap()
    }

    #[test]
    fn prompt_words_and_punctuation_are_known() {
        let t = tok();
        let ids = t
            .encode("Q: What skill should the robot do to pick the red cube? A: ")
            .unwrap();
        assert!(!ids.contains(&t.unk), "{ids:?}");
        assert_eq!(ids.len(), 16);
        let ids = t.encode("pick the zebra").unwrap();
        assert_eq!(ids[2], t.unk);
    }

    #[test]
    fn motions_roundtrip_through_the_vocabulary() {
        let t = tok();
        for phrase in [
            "move arm forward and close gripper",
            "rotate arm counterclockwise",
            "turn base left",
            "stop",
        ] {
            let ids = t.encode(phrase).unwrap();
            assert!(ids.iter().all(|i| t.motion_word_ids.contains(i)));
            let back = t.decode_words(&ids).unwrap();
            assert_eq!(back, phrase);
            LanguageMotion::parse(&back).unwrap();
        }
    }

    #[test]
    fn action_tokens_are_consecutive_and_special() {
        let t = tok();
        assert!(t.is_action_token(t.action_base + 255));
        assert!(!t.is_action_token(t.action_base + 256));
        assert_eq!(t.decode_words(&[t.action_base, t.eos]).unwrap(), "");
    }

    #[test]
    fn broken_tokenizer_files_are_errors() {
        assert!(PolicyTokenizer::from_bytes(b"{", 256).is_err());
        let json = build_tokenizer_json(16);
        let err = PolicyTokenizer::from_bytes(json.as_bytes(), 256)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("<act_16>"), "{err}");
    }
}
