//! WordPiece tokenisation through the `tokenizers` crate, with lengths handled here.

use super::bert::VOCAB;
use super::TextError;
use std::path::Path;

/// Longest token sequence kept, [CLS] and [SEP] included; the model's 512 positions are far
/// more than an action description needs, and a short bound keeps text cross-attention cheap.
pub const MAX_TOKENS: usize = 32;

pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    sep: u32,
}

impl Tokenizer {
    /// The tokenizer from the contents of `path` (a tokenizer.json).
    pub fn from_bytes(json: &[u8], path: &Path) -> Result<Tokenizer, TextError> {
        let mut inner = tokenizers::Tokenizer::from_bytes(json).map_err(|e| TextError::corrupt(path, e))?;
        // The file bakes in padding to 128 and truncation at 128; lengths are handled here.
        inner.with_padding(None);
        inner.with_truncation(None).map_err(|e| TextError::corrupt(path, e))?;
        // Ids past the embedding table would index out of it.
        if inner.get_vocab_size(true) > VOCAB {
            return Err(TextError::corrupt(path, format!("its vocabulary has {} tokens, the model {VOCAB}", inner.get_vocab_size(true))));
        }
        let sep = inner
            .token_to_id("[SEP]")
            .ok_or_else(|| TextError::corrupt(path, "the vocabulary has no [SEP] token"))?;
        Ok(Tokenizer { inner, sep })
    }

    /// Token ids with [CLS] and [SEP], cut to [`MAX_TOKENS`] (the cut keeps the closing
    /// [SEP]) with a warning that names the sentence.
    pub fn encode(&self, sentence: &str) -> Result<Vec<u32>, TextError> {
        let enc = self
            .inner
            .encode(sentence, true)
            .map_err(|e| TextError(format!("cannot tokenise the sentence {sentence:?}: {e}")))?;
        let mut ids = enc.get_ids().to_vec();
        if ids.len() > MAX_TOKENS {
            eprintln!(
                "warning: the sentence {sentence:?} has {} tokens; the text encoder keeps the first {MAX_TOKENS}",
                ids.len()
            );
            ids.truncate(MAX_TOKENS - 1);
            ids.push(self.sep);
        }
        Ok(ids)
    }
}
