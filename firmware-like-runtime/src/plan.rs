//! Placement of parameters from bundle order into engine storage (see [`crate::layout`]).
//!
//! A [`Plan`] lists a network's tensors in bundle order, each with the rule that puts value `k`
//! of the tensor at its storage position: copied, transposed to `[in][out]`, decomposed for
//! EdgeConv, or inverted (standard deviations). The model-bundle loader streams values through
//! it straight from the file bytes into preallocated storage, and it validates every value on the
//! way (finite; standard deviations positive), so no intermediate buffer is needed.

use crate::kernels::panel_index;
use crate::layout::{AuxLayout, Dense, EncoderLayout, Mlp, RndLayout};

/// Why a value was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValueDefect {
    /// NaN or infinite.
    NotFinite,
    /// A standard deviation that is zero or negative.
    NotPositive,
}

impl core::fmt::Display for ValueDefect {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            ValueDefect::NotFinite => "is NaN or infinite",
            ValueDefect::NotPositive => "is a standard deviation of zero or below",
        })
    }
}

/// One tensor and its placement rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Segment {
    /// `len` values copied to `dst..`.
    Copy { dst: usize, len: usize },
    /// `len` standard deviations stored as reciprocals at `dst..`.
    Reciprocal { dst: usize, len: usize },
    /// A `[out][in]` weight stored as `[in][out]` at `dst` (for [`kernels::affine`]).
    Linear { dst: usize, dense: Dense },
    /// A `[out][in]` weight stored as the panel-major `[in][out]` matrix [`kernels::gemm`]
    /// multiplies by.
    Panelled { dst: usize, dense: Dense },
    /// An EdgeConv weight `[c_out][2 c_in]` over `[x_i, x_j - x_i]`, stored as the panel-major
    /// `[c_in][2 c_out]` matrix holding `W_a - W_b` in columns `..c_out` and `W_b` in columns
    /// `c_out..` (see [`crate::encoder`]).
    Edge {
        dst: usize,
        c_in: usize,
        c_out: usize,
    },
}

impl Segment {
    pub(crate) const fn len(&self) -> usize {
        match *self {
            Segment::Copy { len, .. } | Segment::Reciprocal { len, .. } => len,
            Segment::Linear { dense, .. } | Segment::Panelled { dense, .. } => {
                dense.fan_in * dense.fan_out
            }
            Segment::Edge { c_in, c_out, .. } => 2 * c_in * c_out,
        }
    }

    /// Puts value `k` (in bundle order) of this tensor into `storage`.
    #[inline]
    pub(crate) fn place(
        &self,
        storage: &mut [f32],
        k: usize,
        value: f32,
    ) -> Result<(), ValueDefect> {
        if !value.is_finite() {
            return Err(ValueDefect::NotFinite);
        }
        match *self {
            Segment::Copy { dst, .. } => storage[dst + k] = value,
            Segment::Reciprocal { dst, .. } => {
                if value <= 0.0 {
                    return Err(ValueDefect::NotPositive);
                }
                storage[dst + k] = 1.0 / value;
            }
            Segment::Linear { dst, dense } => {
                let (o, c) = (k / dense.fan_in, k % dense.fan_in);
                storage[dst + c * dense.fan_out + o] = value;
            }
            Segment::Panelled { dst, dense } => {
                let (o, c) = (k / dense.fan_in, k % dense.fan_in);
                storage[dst + panel_index(c, o, dense.fan_in, dense.fan_out)] = value;
            }
            Segment::Edge { dst, c_in, c_out } => {
                let (o, cc) = (k / (2 * c_in), k % (2 * c_in));
                if cc < c_in {
                    // W_a[o][cc]; its row's W_b[o][cc] comes later and is subtracted then.
                    storage[dst + panel_index(cc, o, c_in, 2 * c_out)] = value;
                } else {
                    let c = cc - c_in;
                    storage[dst + panel_index(c, o, c_in, 2 * c_out)] -= value;
                    storage[dst + panel_index(c, c_out + o, c_in, 2 * c_out)] = value;
                }
            }
        }
        Ok(())
    }
}

/// Most tensors of one network: the RND (two normalisation vectors, two MLPs of five layers,
/// FiLM's two layers, each weight and bias).
const MAX_SEGMENTS: usize = 2 + 2 * 2 * crate::layout::MAX_MLP_DENSE + 4;

/// The tensors of one network in bundle order.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Plan {
    segments: [Segment; MAX_SEGMENTS],
    count: usize,
}

impl Plan {
    const fn empty() -> Plan {
        Plan {
            segments: [Segment::Copy { dst: 0, len: 0 }; MAX_SEGMENTS],
            count: 0,
        }
    }

    fn push(&mut self, segment: Segment) {
        self.segments[self.count] = segment;
        self.count += 1;
    }

    fn dense(&mut self, dense: Dense) {
        self.push(Segment::Linear {
            dst: dense.weight,
            dense,
        });
        self.push(Segment::Copy {
            dst: dense.bias,
            len: dense.fan_out,
        });
    }

    fn mlp(&mut self, mlp: &Mlp) {
        for &layer in mlp.layers() {
            self.dense(layer);
        }
    }

    pub(crate) fn encoder(layout: &EncoderLayout) -> Plan {
        let mut plan = Plan::empty();
        for layer in layout.edge_layers() {
            plan.push(Segment::Edge {
                dst: layer.weight,
                c_in: layer.c_in,
                c_out: layer.c_out,
            });
            plan.push(Segment::Copy {
                dst: layer.bias,
                len: layer.c_out,
            });
        }
        plan.push(Segment::Panelled {
            dst: layout.shared.weight,
            dense: layout.shared,
        });
        plan.push(Segment::Copy {
            dst: layout.shared.bias,
            len: layout.shared.fan_out,
        });
        plan.dense(layout.latent);
        plan
    }

    pub(crate) fn rnd(layout: &RndLayout) -> Plan {
        let mut plan = Plan::empty();
        plan.push(Segment::Copy {
            dst: layout.mean,
            len: layout.latent,
        });
        plan.push(Segment::Reciprocal {
            dst: layout.std,
            len: layout.latent,
        });
        plan.mlp(&layout.target);
        plan.mlp(&layout.predictor);
        plan.dense(layout.film_hidden);
        plan.dense(layout.film_out);
        plan.dense(layout.target_film_hidden);
        plan.dense(layout.target_film_out);
        plan
    }

    pub(crate) fn aux(layout: &AuxLayout) -> Plan {
        let mut plan = Plan::empty();
        plan.push(Segment::Copy {
            dst: layout.mean,
            len: layout.inputs,
        });
        plan.push(Segment::Reciprocal {
            dst: layout.std,
            len: layout.inputs,
        });
        plan.mlp(&layout.mlp);
        plan
    }

    pub(crate) fn segments(&self) -> &[Segment] {
        &self.segments[..self.count]
    }

    /// Total values in bundle order.
    pub(crate) fn len(&self) -> usize {
        self.segments().iter().map(Segment::len).sum()
    }

    /// Places `values` (bundle order, exactly [`Plan::len`] of them) into `storage`; on a bad
    /// value, its index in `values`.
    pub(crate) fn place_all(
        &self,
        storage: &mut [f32],
        values: &[f32],
    ) -> Result<(), (usize, ValueDefect)> {
        let mut at = 0;
        for segment in self.segments() {
            for k in 0..segment.len() {
                segment
                    .place(storage, k, values[at])
                    .map_err(|defect| (at, defect))?;
                at += 1;
            }
        }
        Ok(())
    }
}
