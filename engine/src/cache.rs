//! The backbone's KV cache as the interface between the slow and the fast
//! system.
//!
//! Two preallocated buffers. An append writes the new frame's keys and
//! values past the published length of the active buffer and only then
//! publishes the longer length; a rebuild prefills the other buffer and then
//! swaps. A reader takes a [`Snapshot`] (buffer, visible length, version) and
//! sees only what was published, never a torn write.

use crate::backend::Backend;
use crate::error::{EngineError, Result};
use crate::model::{Model, Piece, Workspace};

/// Where each part of the sequence sits in a cache buffer.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Layout {
    pub instruction_len: usize,
    /// `(frame index it precedes, first position, token count)`.
    pub notice: Option<(usize, usize, usize)>,
    /// End position (exclusive) of each frame.
    pub frame_ends: Vec<usize>,
    /// The tick at which each frame was observed.
    pub frame_ticks: Vec<u64>,
}

impl Layout {
    /// Positions used.
    pub fn len(&self) -> usize {
        let notice_end = self.notice.map_or(0, |(_, p, n)| p + n);
        self.frame_ends
            .last()
            .copied()
            .unwrap_or(self.instruction_len)
            .max(notice_end)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn frames(&self) -> usize {
        self.frame_ends.len()
    }

    /// Positions that hold the instruction and the first `frames` frames (and
    /// a notice placed before the last of them).
    pub fn prefix_len(&self, frames: usize) -> usize {
        match frames.min(self.frames()) {
            0 => self.instruction_len,
            k => self.frame_ends[k - 1],
        }
    }

    /// Last position of each frame: where the LMDrive heads read.
    pub fn frame_last_tokens(&self) -> Vec<usize> {
        self.frame_ends.iter().map(|e| e - 1).collect()
    }
}

/// A frame observed at `tick`: its visual tokens, `n_visual * hidden` values.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    pub tick: u64,
    pub tokens: &'a [f32],
}

/// The backbone input `[instruction | frames, with the notice before frame
/// `notice.1`]` and where each part lands.
pub fn plan<'a>(
    instruction: &'a [u32],
    frames: &[FrameRef<'a>],
    notice: Option<(&'a [u32], usize)>,
    tokens_per_frame: usize,
) -> (Vec<Piece<'a>>, Layout) {
    let mut pieces = vec![Piece::Tokens(instruction)];
    let mut layout = Layout {
        instruction_len: instruction.len(),
        ..Layout::default()
    };
    let mut pos = instruction.len();
    let notice_at = notice.map(|(t, i)| (t, i.min(frames.len())));
    for j in 0..=frames.len() {
        if let Some((t, i)) = notice_at {
            if i == j && !t.is_empty() {
                pieces.push(Piece::Tokens(t));
                layout.notice = Some((j, pos, t.len()));
                pos += t.len();
            }
        }
        if let Some(f) = frames.get(j) {
            pieces.push(Piece::Embeds(f.tokens));
            pos += tokens_per_frame;
            layout.frame_ends.push(pos);
            layout.frame_ticks.push(f.tick);
        }
    }
    (pieces, layout)
}

/// What a reader may use: buffer `buffer` up to position `len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Snapshot {
    pub buffer: usize,
    pub len: usize,
    pub frames: usize,
    /// Increases with every publish (append or swap).
    pub version: u64,
}

pub struct KvCache<B: Backend> {
    buffers: [B::Kv; 2],
    layouts: [Layout; 2],
    active: usize,
    version: u64,
    capacity: usize,
    /// Rows of one frame (4 visual tokens); the append workspace.
    append_ws: Workspace<B>,
}

impl<B: Backend> KvCache<B> {
    pub fn new(model: &Model<B>, capacity: usize) -> Result<Self> {
        let b = &model.backend;
        let shape = model.kv_shape(capacity);
        Ok(KvCache {
            buffers: [b.alloc_kv(shape)?, b.alloc_kv(shape)?],
            layouts: [Layout::default(), Layout::default()],
            active: 0,
            version: 0,
            capacity,
            append_ws: Workspace::new(b, &model.backbone.stack, model.config.expert.n_visual)?,
        })
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The published state.
    pub fn snapshot(&self) -> Snapshot {
        let l = &self.layouts[self.active];
        Snapshot {
            buffer: self.active,
            len: l.len(),
            frames: l.frames(),
            version: self.version,
        }
    }

    pub fn buffer(&self, i: usize) -> &B::Kv {
        &self.buffers[i]
    }

    pub fn layout(&self, i: usize) -> &Layout {
        &self.layouts[i]
    }

    /// Forgets everything (a new episode); the next use must be a rebuild.
    pub fn clear(&mut self) {
        self.layouts = [Layout::default(), Layout::default()];
        self.version += 1;
    }

    /// Appends one frame to the active buffer and publishes it. Returns the
    /// workspace whose `h` holds the frame's final hidden states.
    pub fn append(&mut self, model: &Model<B>, frame: FrameRef<'_>) -> Result<&Workspace<B>> {
        let start = self.layouts[self.active].len();
        let n = model.config.expert.n_visual;
        if start + n > self.capacity {
            return Err(EngineError::input(format!(
                "append at position {start} would pass the cache capacity of {} positions",
                self.capacity
            )));
        }
        let kv = &mut self.buffers[self.active];
        model.backbone.forward(
            &model.backend,
            &[Piece::Embeds(frame.tokens)],
            kv,
            start,
            &mut self.append_ws,
        )?;
        // Publish only after the write completed.
        let l = &mut self.layouts[self.active];
        l.frame_ends.push(start + n);
        l.frame_ticks.push(frame.tick);
        self.version += 1;
        Ok(&self.append_ws)
    }

    /// Prefills the inactive buffer with the whole sequence, then swaps it in.
    /// Returns the workspace of the prefill (final hidden states in `h`) and
    /// the new layout.
    pub fn rebuild(
        &mut self,
        model: &Model<B>,
        instruction: &[u32],
        frames: &[FrameRef<'_>],
        notice: Option<(&[u32], usize)>,
    ) -> Result<Workspace<B>> {
        let (pieces, layout) = plan(instruction, frames, notice, model.config.expert.n_visual);
        if layout.len() > self.capacity {
            return Err(EngineError::input(format!(
                "the sequence of {} positions does not fit the cache capacity of {}",
                layout.len(),
                self.capacity
            )));
        }
        let target = 1 - self.active;
        let mut ws = Workspace::new(&model.backend, &model.backbone.stack, layout.len())?;
        model.backbone.forward(
            &model.backend,
            &pieces,
            &mut self.buffers[target],
            0,
            &mut ws,
        )?;
        self.layouts[target] = layout;
        self.active = target;
        self.version += 1;
        Ok(ws)
    }
}
