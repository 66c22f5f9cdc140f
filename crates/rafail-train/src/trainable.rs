//! Test support: which float parameters of a module a backward pass reached. A parameter
//! built from a plain tensor (e.g. `Param::map` to a fresh tensor) silently stops training;
//! the networks' tests check that none does.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};

struct Frozen<'a> {
    grads: &'a Gradients,
    frozen: usize,
    total: usize,
}

impl ModuleVisitor for Frozen<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.total += 1;
        if param.val().grad(self.grads).is_none() {
            self.frozen += 1;
        }
    }
}

/// `(frozen, total)`: float parameters of `module` without a gradient in `grads`, and all.
/// BatchNorm running statistics are visited as float parameters too and never have one.
pub(crate) fn frozen_parameters<M: Module>(module: &M, grads: &Gradients) -> (usize, usize) {
    let mut visitor = Frozen {
        grads,
        frozen: 0,
        total: 0,
    };
    module.visit(&mut visitor);
    (visitor.frozen, visitor.total)
}
