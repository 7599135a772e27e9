//! The decoder (layer 7 of `docs/model.md`): an LSTM cell unrolled T steps from `h = c = v_tar`,
//! its own output fed back as input, then a per-step MLP to (x, y).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::nn::{dropout, leaky_relu, Linear, Mode};

/// `torch.nn.LSTMCell` (gate order i, f, g, o) under the name `dec_LT`.
#[derive(Clone, Debug)]
struct LstmCell {
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
}

impl LstmCell {
    fn new(vb: VarBuilder, hidden: usize) -> Result<Self> {
        Ok(LstmCell {
            weight_ih: vb.get((4 * hidden, hidden), "weight_ih")?,
            weight_hh: vb.get((4 * hidden, hidden), "weight_hh")?,
            bias_ih: vb.get(4 * hidden, "bias_ih")?,
            bias_hh: vb.get(4 * hidden, "bias_hh")?,
        })
    }

    fn step(&self, input: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let gates = input
            .matmul(&self.weight_ih.t()?)?
            .broadcast_add(&self.bias_ih)?
            .add(
                &h.matmul(&self.weight_hh.t()?)?
                    .broadcast_add(&self.bias_hh)?,
            )?;
        let gates = gates.chunk(4, 1)?;
        let i = candle_nn::ops::sigmoid(&gates[0])?;
        let f = candle_nn::ops::sigmoid(&gates[1])?;
        let g = gates[2].tanh()?;
        let o = candle_nn::ops::sigmoid(&gates[3])?;
        let c = ((f * c)? + (i * g)?)?;
        let h = (o * c.tanh()?)?;
        Ok((h, c))
    }
}

#[derive(Clone, Debug)]
pub struct Decoder {
    cell: LstmCell,
    dec_l1: Linear,
    dec_l2: Linear,
    dec_l3: Linear,
    future_len: usize,
    dropout: f64,
}

impl Decoder {
    pub fn new(vb: VarBuilder, hidden: usize, future_len: usize, dropout: f64) -> Result<Self> {
        Ok(Decoder {
            cell: LstmCell::new(vb.pp("dec_LT"), hidden)?,
            dec_l1: Linear::new(vb.pp("dec_l1"), hidden, hidden / 2)?,
            dec_l2: Linear::new(vb.pp("dec_l2"), hidden / 2, hidden / 4)?,
            dec_l3: Linear::new(vb.pp("dec_l3"), hidden / 4, 2)?,
            future_len,
            dropout,
        })
    }

    /// Whether the weights are constants (the readout stands for all of them).
    pub fn is_frozen(&self) -> bool {
        self.dec_l3.is_frozen()
    }

    /// `v_tar [B, D]` -> positions `[B, T, 2]`.
    pub fn forward(&self, v_tar: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (mut h, mut c) = (v_tar.clone(), v_tar.clone());
        let mut states = Vec::with_capacity(self.future_len);
        for _ in 0..self.future_len {
            (h, c) = self.cell.step(&h, &h, &c)?;
            states.push(h.clone());
        }
        let hs = Tensor::stack(&states, 1)?; // [B, T, D]
        let x = leaky_relu(&self.dec_l1.forward(&hs)?)?;
        let x = dropout(&x, self.dropout, mode)?;
        let x = leaky_relu(&self.dec_l2.forward(&x)?)?;
        self.dec_l3.forward(&x)
    }
}
