//! Constrained decoding over [`DecodeBatch`]: greedy decoding with continuous
//! batching ([`GreedyBatch`]) and beam search for top-k motions.
//!
//! An action query can only emit action-bin tokens, exactly one per action
//! dimension, so a malformed action never reaches a robot. A motion query can
//! only emit a phrase of the labeler's grammar (up to a length limit), then `<eos>`.

use std::sync::Arc;

use candle_core::{Tensor, D};

use crate::backend::{Backend, DecodeBatch, PrefilledQuery};
use crate::error::{ModelError, Result};
use crate::motion::MotionLabeler;
use crate::vocab::PolicyTokenizer;

/// The two queries of RT-H (a flat RT-2 query is an action query).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum QueryKind {
    /// Language-motion query π_h: generates a motion phrase.
    Motion,
    /// Action query π_l: generates one action-bin token per dimension.
    Action,
}

/// The motion grammar as a token trie: every phrase the labeler can produce,
/// tokenized. A motion query walks it, so it can only emit a grammatical motion.
struct MotionTrie {
    /// Children of each node as (token, child node); node 0 is the root.
    children: Vec<Vec<(u32, usize)>>,
    /// Whether the path to the node is a complete phrase.
    complete: Vec<bool>,
}

impl MotionTrie {
    fn build(phrases: &[Vec<u32>]) -> Self {
        let mut trie = MotionTrie {
            children: vec![vec![]],
            complete: vec![false],
        };
        for phrase in phrases {
            let mut node = 0;
            for &token in phrase {
                node = match trie.children[node].iter().find(|(t, _)| *t == token) {
                    Some(&(_, child)) => child,
                    None => {
                        trie.children.push(vec![]);
                        trie.complete.push(false);
                        let child = trie.children.len() - 1;
                        trie.children[node].push((token, child));
                        child
                    }
                };
            }
            trie.complete[node] = true;
        }
        trie
    }
}

/// Where one decoding row stands under its constraints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowState {
    /// An action query that has emitted `generated` bins.
    Action { generated: usize },
    /// A motion query at a node of the motion grammar.
    Motion { node: usize },
    /// Nothing more may be emitted.
    Done,
}

impl RowState {
    pub fn start(kind: QueryKind) -> Self {
        match kind {
            QueryKind::Action => RowState::Action { generated: 0 },
            QueryKind::Motion => RowState::Motion { node: 0 },
        }
    }
}

/// Which tokens each query may emit at each step: action queries exactly one
/// action-bin token per action dimension; motion queries a phrase of the
/// labeler's grammar, then `<eos>`.
pub struct Constraints {
    vocab_size: usize,
    action_mask: Vec<f32>,
    trie: MotionTrie,
    pub bos: u32,
    pub eos: u32,
    pub action_dims: usize,
}

impl Constraints {
    pub fn new(
        tokenizer: &PolicyTokenizer,
        labeler: &MotionLabeler,
        vocab_size: usize,
        action_dims: usize,
        max_motion_tokens: usize,
    ) -> Result<Self> {
        let mut action_mask = vec![f32::NEG_INFINITY; vocab_size];
        for &id in tokenizer.action_ids() {
            let id = id as usize;
            if id >= vocab_size {
                return Err(ModelError::Tokenizer(format!(
                    "action token id {id} is outside the model's vocabulary of {vocab_size}"
                )));
            }
            action_mask[id] = 0.0;
        }
        let mut phrases = Vec::new();
        for phrase in labeler.all_phrases() {
            let ids = tokenizer.encode(&phrase)?;
            if ids
                .iter()
                .any(|&t| t as usize >= vocab_size || Some(t) == tokenizer.unk)
            {
                return Err(ModelError::Tokenizer(format!(
                    "motion {phrase:?} does not tokenize within the vocabulary"
                )));
            }
            if ids.len() <= max_motion_tokens {
                phrases.push(ids);
            }
        }
        Ok(Self {
            vocab_size,
            action_mask,
            trie: MotionTrie::build(&phrases),
            bos: tokenizer.bos,
            eos: tokenizer.eos,
            action_dims,
        })
    }

    fn allowed_mask(&self, state: RowState, out: &mut Vec<f32>) {
        match state {
            RowState::Action { .. } => out.extend_from_slice(&self.action_mask),
            RowState::Motion { node } => {
                let start = out.len();
                out.extend(std::iter::repeat_n(f32::NEG_INFINITY, self.vocab_size));
                for &(token, _) in &self.trie.children[node] {
                    out[start + token as usize] = 0.0;
                }
                if self.trie.complete[node] {
                    out[start + self.eos as usize] = 0.0;
                }
            }
            RowState::Done => {
                let start = out.len();
                out.extend(std::iter::repeat_n(f32::NEG_INFINITY, self.vocab_size));
                out[start + self.eos as usize] = 0.0;
            }
        }
    }

    /// Logits `[B, vocab]` with every token the row may not emit at -inf.
    pub fn mask_logits(&self, logits: &Tensor, rows: &[RowState]) -> Result<Tensor> {
        let mut mask = Vec::with_capacity(rows.len() * self.vocab_size);
        for &row in rows {
            self.allowed_mask(row, &mut mask);
        }
        let mask = Tensor::from_vec(mask, (rows.len(), self.vocab_size), logits.device())?;
        Ok((logits + mask)?)
    }

    /// Greedy choice per row under the constraints.
    pub fn greedy(&self, logits: &Tensor, rows: &[RowState]) -> Result<Vec<u32>> {
        Ok(self
            .mask_logits(logits, rows)?
            .argmax(D::Minus1)?
            .to_vec1::<u32>()?)
    }

    /// The state after emitting `token`; `Done` once the query is complete.
    pub fn advance(&self, state: RowState, token: u32) -> RowState {
        match state {
            RowState::Action { generated } if generated + 1 < self.action_dims => {
                RowState::Action {
                    generated: generated + 1,
                }
            }
            RowState::Motion { node } if token != self.eos => {
                match self.trie.children[node].iter().find(|(t, _)| *t == token) {
                    Some(&(_, child)) if !self.trie.children[child].is_empty() => {
                        RowState::Motion { node: child }
                    }
                    _ => RowState::Done,
                }
            }
            _ => RowState::Done,
        }
    }
}

/// A finished query: its tag, generated tokens (without `<eos>`) and, when
/// asked for, the raw logits of each step.
#[derive(Debug, Clone)]
pub struct Finished<T> {
    pub tag: T,
    pub kind: QueryKind,
    pub tokens: Vec<u32>,
    pub step_logits: Vec<Vec<f32>>,
}

struct ActiveRow<T> {
    tag: T,
    kind: QueryKind,
    state: RowState,
    generated: Vec<u32>,
    step_logits: Vec<Vec<f32>>,
}

/// Continuous greedy batching: queries join at any time and leave as soon as
/// they finish; every [`GreedyBatch::step`] advances all live queries by one token.
pub struct GreedyBatch<T> {
    batch: DecodeBatch,
    rows: Vec<ActiveRow<T>>,
    keep_logits: bool,
}

impl<T> GreedyBatch<T> {
    pub fn new(model: &Backend, keep_logits: bool) -> Self {
        Self {
            batch: model.new_batch(),
            rows: vec![],
            keep_logits,
        }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn join(&mut self, tag: T, kind: QueryKind, query: Arc<PrefilledQuery>) -> Result<()> {
        self.batch.join(query)?;
        self.rows.push(ActiveRow {
            tag,
            kind,
            state: RowState::start(kind),
            generated: vec![],
            step_logits: vec![],
        });
        Ok(())
    }

    /// Drops the rows whose tag fails `keep` (their caller has gone).
    pub fn retain(&mut self, keep: impl Fn(&T) -> bool) -> Result<()> {
        let live: Vec<usize> = (0..self.rows.len())
            .filter(|&i| keep(&self.rows[i].tag))
            .collect();
        if live.len() == self.rows.len() {
            return Ok(());
        }
        self.batch.retain(&live)?;
        let mut i = 0;
        self.rows.retain(|_| {
            i += 1;
            live.binary_search(&(i - 1)).is_ok()
        });
        Ok(())
    }

    /// One decode step for all live rows; returns the rows that finished.
    pub fn step(&mut self, model: &Backend, constraints: &Constraints) -> Result<Vec<Finished<T>>> {
        if self.rows.is_empty() {
            return Ok(vec![]);
        }
        let inputs: Vec<u32> = self
            .rows
            .iter()
            .map(|r| *r.generated.last().unwrap_or(&constraints.bos))
            .collect();
        let logits = model.decode_step(&mut self.batch, &inputs)?;
        let states: Vec<RowState> = self.rows.iter().map(|r| r.state).collect();
        let chosen = constraints.greedy(&logits, &states)?;
        if self.keep_logits {
            for (row, l) in self.rows.iter_mut().zip(logits.to_vec2::<f32>()?) {
                row.step_logits.push(l);
            }
        }
        for (row, token) in self.rows.iter_mut().zip(chosen) {
            row.generated.push(token);
            row.state = constraints.advance(row.state, token);
        }
        let (done, live): (Vec<usize>, Vec<usize>) =
            (0..self.rows.len()).partition(|&i| self.rows[i].state == RowState::Done);
        if done.is_empty() {
            return Ok(vec![]);
        }
        self.batch.retain(&live)?;
        let mut finished = Vec::with_capacity(done.len());
        let mut kept = Vec::with_capacity(live.len());
        for (i, mut row) in std::mem::take(&mut self.rows).into_iter().enumerate() {
            if done.binary_search(&i).is_ok() {
                if row.generated.last() == Some(&constraints.eos) {
                    row.generated.pop();
                }
                finished.push(Finished {
                    tag: row.tag,
                    kind: row.kind,
                    tokens: row.generated,
                    step_logits: row.step_logits,
                });
            } else {
                kept.push(row);
            }
        }
        self.rows = kept;
        Ok(finished)
    }
}

/// A motion query and the phrase it is expected to produce: usually the
/// motion its session used last step, since a language motion lasts many
/// control steps.
pub struct MotionDraft<'a> {
    pub query: &'a PrefilledQuery,
    pub draft: &'a [u32],
}

/// Checks each draft in one teacher-forced decoder pass over `[<bos>; draft]`
/// instead of one decode step per token: a draft is accepted when constrained
/// greedy decoding over that pass's logits emits exactly the draft and then
/// ends, which is what step-by-step decoding emits (their logits agree within
/// float rounding: `teacher_forcing_computes_what_incremental_decoding_computes`).
/// Returns the accepted phrase per draft, or `None` where decoding must run
/// step by step. All queries must be motion queries; the draft never changes
/// a result, only how fast it comes.
pub fn verify_motion_drafts(
    model: &Backend,
    constraints: &Constraints,
    drafts: &[MotionDraft<'_>],
) -> Result<Vec<Option<Vec<u32>>>> {
    let limit = model.max_decode_len();
    let checked: Vec<usize> = (0..drafts.len())
        .filter(|&i| {
            let draft = drafts[i].draft;
            !draft.is_empty() && draft.len() < limit && !draft.contains(&constraints.eos)
        })
        .collect();
    let mut out: Vec<Option<Vec<u32>>> = vec![None; drafts.len()];
    let Some(longest) = checked.iter().map(|&i| drafts[i].draft.len()).max() else {
        return Ok(out);
    };
    let positions = longest + 1;
    let mut inputs = Vec::with_capacity(checked.len() * positions);
    // The state before each position and the token the draft says comes there.
    let mut states = Vec::with_capacity(checked.len() * positions);
    let mut expected = Vec::with_capacity(checked.len() * positions);
    for &i in &checked {
        let draft = drafts[i].draft;
        inputs.push(constraints.bos);
        inputs.extend_from_slice(draft);
        inputs.extend(std::iter::repeat_n(constraints.eos, longest - draft.len()));
        let mut state = RowState::start(QueryKind::Motion);
        for p in 0..positions {
            let token = draft.get(p).copied().unwrap_or(constraints.eos);
            states.push(state);
            expected.push(if state == RowState::Done {
                None
            } else {
                Some(token)
            });
            if state != RowState::Done {
                state = constraints.advance(state, token);
            }
        }
    }
    let ids = Tensor::from_vec(inputs, (checked.len(), positions), model.device())?;
    let queries: Vec<&PrefilledQuery> = checked.iter().map(|&i| drafts[i].query).collect();
    let logits = model
        .decode_teacher_forced(&queries, &ids)?
        .reshape((checked.len() * positions, ()))?;
    let chosen = constraints.greedy(&logits, &states)?;
    for (row, &i) in checked.iter().enumerate() {
        let span = row * positions..(row + 1) * positions;
        let draft = drafts[i].draft;
        // Where the draft's own path through the grammar ends: at a leaf
        // after its last token, or at <eos> right after it.
        let ends = expected[span.clone()].iter().flatten().count();
        let agrees = expected[span.clone()]
            .iter()
            .zip(&chosen[span])
            .all(|(e, c)| e.is_none_or(|e| e == *c));
        if agrees && (ends == draft.len() || ends == draft.len() + 1) {
            out[i] = Some(draft.to_vec());
        }
    }
    Ok(out)
}

/// Decodes all queries together to completion; results in input order.
pub fn decode_greedy(
    model: &Backend,
    constraints: &Constraints,
    queries: Vec<(QueryKind, Arc<PrefilledQuery>)>,
    keep_logits: bool,
) -> Result<Vec<Finished<usize>>> {
    let count = queries.len();
    let mut batch = GreedyBatch::new(model, keep_logits);
    for (i, (kind, q)) in queries.into_iter().enumerate() {
        batch.join(i, kind, q)?;
    }
    let mut out: Vec<Option<Finished<usize>>> = (0..count).map(|_| None).collect();
    while !batch.is_empty() {
        for f in batch.step(model, constraints)? {
            let i = f.tag;
            out[i] = Some(f);
        }
    }
    Ok(out
        .into_iter()
        .map(|f| f.expect("every query finishes"))
        .collect())
}

/// One beam-search result: motion tokens (without `<eos>`) and their total log-probability.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    pub tokens: Vec<u32>,
    pub log_prob: f32,
}

/// Beam search over a motion query; returns up to `top_k` distinct finished
/// hypotheses, best first, scored by summed log-probability.
pub fn beam_search_motions(
    model: &Backend,
    constraints: &Constraints,
    query: Arc<PrefilledQuery>,
    beam_width: usize,
    top_k: usize,
) -> Result<Vec<Hypothesis>> {
    if beam_width == 0 || top_k == 0 || top_k > beam_width {
        return Err(ModelError::InvalidPrompt(format!(
            "beam search needs 1 <= top_k ({top_k}) <= beam_width ({beam_width})"
        )));
    }
    let mut batch = model.new_batch();
    batch.join(query)?;
    let mut beams: Vec<(Hypothesis, RowState)> = vec![(
        Hypothesis {
            tokens: vec![],
            log_prob: 0.0,
        },
        RowState::start(QueryKind::Motion),
    )];
    let mut inputs = vec![constraints.bos];
    let mut finished: Vec<Hypothesis> = vec![];
    while !beams.is_empty() {
        let logits = model.decode_step(&mut batch, &inputs)?;
        let states: Vec<RowState> = beams.iter().map(|b| b.1).collect();
        let log_probs =
            candle_nn::ops::log_softmax(&constraints.mask_logits(&logits, &states)?, D::Minus1)?
                .to_vec2::<f32>()?;
        let mut candidates: Vec<(f32, usize, u32)> = Vec::new();
        for (parent, row) in log_probs.iter().enumerate() {
            for (token, &lp) in row.iter().enumerate() {
                if lp.is_finite() {
                    candidates.push((beams[parent].0.log_prob + lp, parent, token as u32));
                }
            }
        }
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
        candidates.truncate(beam_width);
        let mut next_beams = Vec::new();
        let mut parents = Vec::new();
        inputs.clear();
        for (score, parent, token) in candidates {
            let mut tokens = beams[parent].0.tokens.clone();
            tokens.push(token);
            let state = constraints.advance(beams[parent].1, token);
            if state == RowState::Done {
                if tokens.last() == Some(&constraints.eos) {
                    tokens.pop();
                }
                if !finished.iter().any(|h| h.tokens == tokens) {
                    finished.push(Hypothesis {
                        tokens,
                        log_prob: score,
                    });
                }
            } else {
                next_beams.push((
                    Hypothesis {
                        tokens,
                        log_prob: score,
                    },
                    state,
                ));
                parents.push(parent);
                inputs.push(token);
            }
        }
        finished.sort_by(|a, b| b.log_prob.total_cmp(&a.log_prob));
        // Log-probabilities only fall, so no live beam can beat a full top-k.
        let best_live = next_beams
            .first()
            .map_or(f32::NEG_INFINITY, |b| b.0.log_prob);
        if finished.len() >= top_k && best_live <= finished[top_k - 1].log_prob {
            break;
        }
        if !parents.is_empty() {
            batch.retain(&parents)?;
        }
        beams = next_beams;
    }
    finished.truncate(top_k);
    Ok(finished)
}
