//! CLIP BPE tokens of the prompts, from the vocabulary shipped with the maintained
//! `instant-clip-tokenizer` crate (the OpenAI `bpe_simple_vocab_16e6` file). The prompt
//! learners of CoOp / CoCoOp put `n_ctx` context vectors between the start token and the
//! tokens of "<affordance words>."; the end-of-text position, where the text transformer is
//! pooled, is therefore 1 + n_ctx + (number of tokens of "<words>.").

use super::ModelError;
use instant_clip_tokenizer::{Token, Tokenizer};

/// The CLIP BPE tokenizer.
pub struct ClipTokenizer {
    inner: Tokenizer,
}

impl std::fmt::Debug for ClipTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ClipTokenizer")
    }
}

impl Default for ClipTokenizer {
    fn default() -> Self {
        Self::new()
    }
}

impl ClipTokenizer {
    pub fn new() -> Self {
        Self { inner: Tokenizer::new() }
    }

    /// Token ids of `text` (lower-cased, no start or end marker).
    pub fn encode(&self, text: &str) -> Vec<u16> {
        let mut out = Vec::new();
        self.inner.encode(text, &mut out);
        out.into_iter().map(Token::to_u16).collect()
    }

    pub fn start_of_text(&self) -> u16 {
        self.inner.start_of_text().to_u16()
    }

    pub fn end_of_text(&self) -> u16 {
        self.inner.end_of_text().to_u16()
    }

    /// Tokens of the words of an affordance prompt with its full stop: `grasp_sleeve` ->
    /// tokens of "grasp sleeve.".
    pub fn prompt_words(&self, affordance: &str) -> Vec<u16> {
        self.encode(&format!("{}.", agdo_core::vocab::prompt_text(affordance)))
    }

    /// End-of-text position of the prompt of `affordance` behind `n_ctx` context vectors.
    pub fn eot_position(&self, affordance: &str, n_ctx: i64, context_length: i64) -> Result<i64, ModelError> {
        let eot = 1 + n_ctx + self.prompt_words(affordance).len() as i64;
        if eot >= context_length {
            return Err(ModelError::Prompt {
                prompt: affordance.to_owned(),
                reason: format!("{n_ctx} context vectors plus its words need {} of {context_length} tokens", eot + 1),
            });
        }
        Ok(eot)
    }

    /// The full token row CoOp builds for an affordance: start, `n_ctx` placeholders ("x"),
    /// the words, end, zero padding to `context_length`.
    pub fn prompt_row(&self, affordance: &str, n_ctx: i64, context_length: i64) -> Result<Vec<i64>, ModelError> {
        let eot = self.eot_position(affordance, n_ctx, context_length)?;
        let placeholder = self.encode("X");
        let mut row = vec![i64::from(self.start_of_text())];
        for _ in 0..n_ctx {
            row.extend(placeholder.iter().map(|&t| i64::from(t)));
        }
        row.extend(self.prompt_words(affordance).into_iter().map(i64::from));
        row.push(i64::from(self.end_of_text()));
        debug_assert_eq!(row.len() as i64, eot + 1);
        row.resize(context_length as usize, 0);
        Ok(row)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn grasp_sleeve_tokens_and_eot() {
        let t = ClipTokenizer::new();
        // "grasp</w>", "sleeve</w>", ".</w>" in the OpenAI vocabulary.
        assert_eq!(t.prompt_words("grasp_sleeve"), vec![34975, 10536, 269]);
        assert_eq!(t.eot_position("grasp_sleeve", 8, 77).unwrap(), 12);
        let row = t.prompt_row("grasp_sleeve", 8, 77).unwrap();
        assert_eq!(row.len(), 77);
        assert_eq!(row[0], 49406);
        assert_eq!(row[12], 49407);
        assert_eq!(row[13], 0);
    }

    #[test]
    fn too_long_prompt_is_refused() {
        let t = ClipTokenizer::new();
        assert!(t.eot_position("grasp_sleeve", 74, 77).is_err());
    }
}
