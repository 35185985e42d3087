//! The backbone's KV cache as the interface between the slow and the fast
//! system.
//!
//! Two preallocated buffers, shared by the thread that ticks (the readers)
//! and the slow system (one writer, run inline or on its worker thread). An
//! append writes the new frame's keys and values past the published length
//! of the active buffer and publishes the longer length only after its
//! writer synchronized (the work is done, on the device too); a rebuild
//! prefills the other buffer and then swaps. A reader takes a [`ReadLease`]
//! on the published state ([`Published`]: buffer, layout, content, version)
//! and sees only what was published, never a torn write: positions past the
//! published length are never read, and a rebuild waits until no lease on
//! its target buffer (taken before the last swap) is left before writing it.
//! [`KvCache::clear`] starts a new generation: whatever a writer started
//! before it is not published.

use crate::backend::Backend;
use crate::error::{EngineError, Result};
use crate::model::{Model, Piece};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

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
    /// Increases with every publish (append, swap or clear).
    pub version: u64,
}

/// A frame of the context: observed at tick `tick`, at wall-clock `observed`.
#[derive(Clone)]
pub struct ContextFrame {
    pub tick: u64,
    pub observed: Instant,
    pub tokens: Arc<[f32]>,
}

impl std::fmt::Debug for ContextFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "frame@{}({} values)", self.tick, self.tokens.len())
    }
}

impl PartialEq for ContextFrame {
    fn eq(&self, other: &Self) -> bool {
        self.tick == other.tick
            && self.observed == other.observed
            && (Arc::ptr_eq(&self.tokens, &other.tokens) || self.tokens == other.tokens)
    }
}

/// A published state of one cache buffer: what it holds (instruction,
/// notice, frames), where ([`Layout`]), and its version. Immutable: a new
/// publish makes a new one.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Published {
    /// Increases with every publish of either buffer (append, swap, clear).
    pub version: u64,
    /// The buffer it lives in.
    pub buffer: usize,
    pub layout: Layout,
    /// The instruction tokens; `None` in an empty (new or cleared) cache.
    pub instruction: Option<Arc<[u32]>>,
    /// The notice tokens; where they sit is `layout.notice`.
    pub notice: Option<Arc<[u32]>>,
    /// The frames, oldest first (`layout.frame_ends` gives their positions).
    pub frames: Vec<ContextFrame>,
}

impl Published {
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            buffer: self.buffer,
            len: self.layout.len(),
            frames: self.layout.frames(),
            version: self.version,
        }
    }

    /// The frames as [`plan`] takes them: a prefill of `plan(instruction,
    /// frame_refs, notice)` computes exactly this state.
    pub fn frame_refs(&self) -> Vec<FrameRef<'_>> {
        self.frames
            .iter()
            .map(|f| FrameRef {
                tick: f.tick,
                tokens: &f.tokens,
            })
            .collect()
    }

    /// The notice as [`plan`] takes it: tokens and the frame they precede.
    pub fn notice_ref(&self) -> Option<(&[u32], usize)> {
        match (&self.notice, self.layout.notice) {
            (Some(t), Some((at, _, _))) => Some((t, at)),
            _ => None,
        }
    }
}

struct State {
    /// The published state of each buffer; `active`'s is what readers see.
    published: [Arc<Published>; 2],
    active: usize,
    version: u64,
    /// Leases held on each buffer.
    readers: [usize; 2],
    /// Bumped by `clear`: work started before it is not published.
    generation: u64,
}

pub struct KvCache<B: Backend> {
    buffers: [B::Kv; 2],
    capacity: usize,
    state: Mutex<State>,
    released: Condvar,
}

/// A reader's hold on the published state. Until it is dropped, no rebuild
/// writes its buffer (appends write only past its length).
pub struct ReadLease<'a, B: Backend> {
    cache: &'a KvCache<B>,
    pub published: Arc<Published>,
}

impl<B: Backend> ReadLease<'_, B> {
    /// The buffer, valid up to `published.layout.len()`.
    pub fn kv(&self) -> &B::Kv {
        &self.cache.buffers[self.published.buffer]
    }
}

impl<B: Backend> Drop for ReadLease<'_, B> {
    fn drop(&mut self) {
        let mut s = self.cache.lock();
        s.readers[self.published.buffer] -= 1;
        drop(s);
        self.cache.released.notify_all();
    }
}

/// Where an append writes: positions `start..` of the active buffer, past
/// the published length of `base`.
#[derive(Debug, Clone)]
pub struct AppendSlot {
    pub buffer: usize,
    pub start: usize,
    generation: u64,
    base: Arc<Published>,
}

/// Where a rebuild writes: the inactive buffer, no lease left on it.
#[derive(Debug, Clone, Copy)]
pub struct RebuildSlot {
    pub buffer: usize,
    generation: u64,
}

impl<B: Backend> KvCache<B> {
    pub fn new(model: &Model<B>, capacity: usize) -> Result<Self> {
        let b = &model.backend;
        let shape = model.kv_shape(capacity);
        crate::memory::check_kv_fits(b, shape, 2)?;
        let empty = |buffer| {
            Arc::new(Published {
                buffer,
                ..Published::default()
            })
        };
        Ok(KvCache {
            buffers: [b.alloc_kv(shape)?, b.alloc_kv(shape)?],
            capacity,
            state: Mutex::new(State {
                published: [empty(0), empty(1)],
                active: 0,
                version: 0,
                readers: [0, 0],
                generation: 0,
            }),
            released: Condvar::new(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // The state is plain bookkeeping, consistent at every unlock.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The published state.
    pub fn snapshot(&self) -> Snapshot {
        self.published().snapshot()
    }

    /// The published state, in full.
    pub fn published(&self) -> Arc<Published> {
        let s = self.lock();
        s.published[s.active].clone()
    }

    pub fn buffer(&self, i: usize) -> &B::Kv {
        &self.buffers[i]
    }

    /// A lease on the published state (no allocation: one reference count).
    pub fn read(&self) -> ReadLease<'_, B> {
        let mut s = self.lock();
        let active = s.active;
        s.readers[active] += 1;
        ReadLease {
            cache: self,
            published: s.published[active].clone(),
        }
    }

    /// Forgets everything (a new episode); the next use must be a rebuild.
    /// Work a writer started before is not published.
    pub fn clear(&self) {
        let mut s = self.lock();
        s.generation += 1;
        s.version += 1;
        let version = s.version;
        for (i, p) in s.published.iter_mut().enumerate() {
            *p = Arc::new(Published {
                version,
                buffer: i,
                ..Published::default()
            });
        }
    }

    /// Counts [`Self::clear`]s: work scheduled before the latest is moot.
    pub fn generation(&self) -> u64 {
        self.lock().generation
    }

    /// Where an append of `rows` positions writes (the writer's side; one
    /// writer at a time). `None` when the cache was cleared after
    /// `generation`, the one the append was scheduled in.
    pub fn append_slot(&self, rows: usize, generation: u64) -> Result<Option<AppendSlot>> {
        let s = self.lock();
        if s.generation != generation {
            return Ok(None);
        }
        let base = s.published[s.active].clone();
        let start = base.layout.len();
        if base.instruction.is_none() {
            return Err(EngineError::input(
                "append to an empty cache: it needs a rebuild first",
            ));
        }
        if start + rows > self.capacity {
            return Err(EngineError::input(format!(
                "append at position {start} would pass the cache capacity of {} positions",
                self.capacity
            )));
        }
        Ok(Some(AppendSlot {
            buffer: s.active,
            start,
            generation: s.generation,
            base,
        }))
    }

    /// Publishes `frame`, whose keys and values the writer wrote at
    /// `slot.start..` and synchronized. `None` (nothing published) when the
    /// cache was cleared or changed since the slot was taken.
    pub fn publish_append(
        &self,
        slot: &AppendSlot,
        frame: ContextFrame,
        rows: usize,
    ) -> Option<Arc<Published>> {
        // Built outside the lock: readers never wait on an allocation.
        let mut next = (*slot.base).clone();
        next.layout.frame_ends.push(slot.start + rows);
        next.layout.frame_ticks.push(frame.tick);
        next.frames.push(frame);
        let mut next = Arc::new(next);
        let mut s = self.lock();
        let current = &s.published[s.active];
        if s.generation != slot.generation
            || s.active != slot.buffer
            || current.version != slot.base.version
        {
            return None;
        }
        s.version += 1;
        Arc::get_mut(&mut next).expect("not shared yet").version = s.version;
        s.published[slot.buffer] = next.clone();
        Some(next)
    }

    /// The buffer a rebuild writes: the inactive one, once no lease on it is
    /// left (a tick that took it before the last swap). Waits for that tick
    /// only, never for more: new leases go to the active buffer.
    pub fn rebuild_slot(&self) -> RebuildSlot {
        let generation = self.generation();
        self.rebuild_slot_in(generation)
            .expect("the current generation")
    }

    /// As [`Self::rebuild_slot`] for a rebuild scheduled in `generation`:
    /// `None` when the cache was cleared since.
    pub fn rebuild_slot_in(&self, generation: u64) -> Option<RebuildSlot> {
        let mut s = self.lock();
        let target = 1 - s.active;
        while s.readers[target] > 0 {
            s = self
                .released
                .wait(s)
                .unwrap_or_else(|poisoned| poisoned.into_inner());
        }
        (s.generation == generation).then(|| RebuildSlot {
            buffer: 1 - s.active,
            generation: s.generation,
        })
    }

    /// Swaps in the rebuilt buffer: `state` (its version is assigned here)
    /// becomes what readers see. `None` when the cache was cleared since the
    /// slot was taken.
    pub fn publish_rebuild(&self, slot: RebuildSlot, state: Published) -> Option<Arc<Published>> {
        let mut next = Arc::new(Published {
            buffer: slot.buffer,
            ..state
        });
        let mut s = self.lock();
        if s.generation != slot.generation || s.active == slot.buffer {
            return None;
        }
        s.version += 1;
        Arc::get_mut(&mut next).expect("not shared yet").version = s.version;
        s.published[slot.buffer] = next.clone();
        s.active = slot.buffer;
        Some(next)
    }

    /// Checks that `layout` fits the buffers.
    pub fn check_fits(&self, layout: &Layout) -> Result<()> {
        if layout.len() > self.capacity {
            return Err(EngineError::input(format!(
                "the sequence of {} positions does not fit the cache capacity of {}",
                layout.len(),
                self.capacity
            )));
        }
        Ok(())
    }
}

/// The pieces and layout of a prefill of `instruction`, `frames` and `notice`.
pub fn plan_context<'a>(
    instruction: &'a [u32],
    frames: &'a [ContextFrame],
    notice: Option<(&'a [u32], usize)>,
    tokens_per_frame: usize,
) -> (Vec<Piece<'a>>, Layout) {
    let refs: Vec<FrameRef<'a>> = frames
        .iter()
        .map(|f| FrameRef {
            tick: f.tick,
            tokens: &f.tokens,
        })
        .collect();
    plan(instruction, &refs, notice, tokens_per_frame)
}
