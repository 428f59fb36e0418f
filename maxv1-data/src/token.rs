//! nuScenes tokens in 16 bytes.
//!
//! Real tokens are 32 lowercase hex characters; they are stored as their 16 bytes so that the
//! 2.6 million `sample_data` records of v1.0-trainval cost no heap allocation per token.
//! Any other string (visibility tokens are "1".."4", and nothing in the devkit checks the
//! format) is kept verbatim, so every token round-trips exactly.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer, de};

/// A table token.
#[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Token {
    /// 32 lowercase hex characters, as bytes.
    Hex([u8; 16]),
    /// Any other string, verbatim.
    Text(Box<str>),
}

impl Token {
    /// Parses a token string; never fails (non-hex strings are kept as text).
    pub fn new(s: &str) -> Token {
        parse_hex(s).map_or_else(|| Token::Text(s.into()), Token::Hex)
    }

    /// Builds a hex token from 16 bytes (used by the synthetic world).
    pub fn from_bytes(bytes: [u8; 16]) -> Token {
        Token::Hex(bytes)
    }
}

fn hex_val(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    }
}

fn parse_hex(s: &str) -> Option<[u8; 16]> {
    let b = s.as_bytes();
    if b.len() != 32 {
        return None;
    }
    let mut out = [0u8; 16];
    for (i, o) in out.iter_mut().enumerate() {
        *o = (hex_val(b[2 * i])? << 4) | hex_val(b[2 * i + 1])?;
    }
    Some(out)
}

impl fmt::Display for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Token::Hex(b) => b.iter().try_for_each(|x| write!(f, "{x:02x}")),
            Token::Text(s) => f.write_str(s),
        }
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Token({self})")
    }
}

impl Serialize for Token {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

struct TokenVisitor;

impl de::Visitor<'_> for TokenVisitor {
    type Value = Token;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a token string")
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<Token, E> {
        Ok(Token::new(v))
    }
}

impl<'de> Deserialize<'de> for Token {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Token, D::Error> {
        d.deserialize_str(TokenVisitor)
    }
}

/// Serde helpers for `prev`/`next` links, where `""` marks the end of a chain.
pub mod link {
    use super::*;

    /// Serialises `None` as `""`.
    pub fn serialize<S: Serializer>(v: &Option<Token>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(t) => t.serialize(s),
            None => s.serialize_str(""),
        }
    }

    struct LinkVisitor;
    impl de::Visitor<'_> for LinkVisitor {
        type Value = Option<Token>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a token string or \"\"")
        }
        fn visit_str<E: de::Error>(self, v: &str) -> Result<Option<Token>, E> {
            Ok((!v.is_empty()).then(|| Token::new(v)))
        }
    }

    /// Deserialises `""` as `None`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Token>, D::Error> {
        d.deserialize_str(LinkVisitor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_tokens_are_compact_and_round_trip() {
        let s = "ca9a282c9e77460f8360f564131a8af5";
        let t = Token::new(s);
        assert!(matches!(t, Token::Hex(_)));
        assert_eq!(t.to_string(), s);
        assert_eq!(serde_json::to_string(&t).unwrap(), format!("\"{s}\""));
    }

    #[test]
    fn other_strings_are_kept_verbatim() {
        for s in ["1", "CA9A282C9E77460F8360F564131A8AF5", "not-a-token", ""] {
            let t: Token = serde_json::from_str(&format!("\"{s}\"")).unwrap();
            assert!(matches!(t, Token::Text(_)), "{s}");
            assert_eq!(t.to_string(), s);
        }
    }

    #[test]
    fn empty_link_is_none() {
        #[derive(Deserialize, Serialize)]
        struct L {
            #[serde(with = "link")]
            prev: Option<Token>,
        }
        let l: L = serde_json::from_str(r#"{"prev": ""}"#).unwrap();
        assert!(l.prev.is_none());
        assert_eq!(serde_json::to_string(&l).unwrap(), r#"{"prev":""}"#);
    }
}
