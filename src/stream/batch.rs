//! Runs the due work of many sessions together: one tick encodes every frame
//! that any session's due step needs, runs all those steps as one batch, and
//! decodes all the new latents as one batch. The graphs treat every batch row
//! on its own, so a session's results do not depend on which others shared
//! its batches: batched equals alone, and the offline loop is this same tick
//! over one session.

use std::borrow::BorrowMut;

use super::session::Session;
use crate::model::{Inference, ModelError};

/// Reusable buffers for ticks.
#[derive(Default)]
pub struct Batcher {
    frames: Vec<f32>,
    frame_counts: Vec<usize>,
    encodings: Vec<f32>,
    past: Vec<f32>,
    future_reversed: Vec<f32>,
    previous: Vec<f32>,
    stepping: Vec<usize>,
    latents: Vec<f32>,
    decoded: Vec<f32>,
}

impl Batcher {
    /// One round of work over `sessions`; returns the steps run (0 when no
    /// session had a step due).
    pub fn tick<S: BorrowMut<Session>>(
        &mut self,
        sessions: &mut [S],
        inference: &mut Inference,
    ) -> Result<usize, ModelError> {
        self.encode_due_frames(sessions, inference)?;
        self.past.clear();
        self.future_reversed.clear();
        self.previous.clear();
        self.stepping.clear();
        for (index, session) in sessions.iter_mut().enumerate() {
            let (past, future, previous) = (
                &mut self.past,
                &mut self.future_reversed,
                &mut self.previous,
            );
            if session.borrow_mut().step_inputs(past, future, previous) {
                self.stepping.push(index);
            }
        }
        let rows = self.stepping.len();
        if rows == 0 {
            return Ok(0);
        }
        self.latents.clear();
        inference.step(
            &self.past,
            &self.future_reversed,
            &self.previous,
            rows,
            &mut self.latents,
        )?;
        self.decoded.clear();
        inference.decode(&self.latents, rows, &mut self.decoded)?;
        let latent = self.latents.len() / rows;
        let decoded = self.decoded.len() / rows;
        for (row, &index) in self.stepping.iter().enumerate() {
            sessions[index].borrow_mut().complete_step(
                &self.latents[row * latent..(row + 1) * latent],
                &self.decoded[row * decoded..(row + 1) * decoded],
            );
        }
        Ok(rows)
    }

    fn encode_due_frames<S: BorrowMut<Session>>(
        &mut self,
        sessions: &mut [S],
        inference: &mut Inference,
    ) -> Result<(), ModelError> {
        self.frames.clear();
        self.frame_counts.clear();
        for session in sessions.iter_mut() {
            let count = session.borrow_mut().frames_to_encode(&mut self.frames);
            self.frame_counts.push(count);
        }
        let rows: usize = self.frame_counts.iter().sum();
        if rows == 0 {
            return Ok(());
        }
        self.encodings.clear();
        inference.encode(&self.frames, rows, &mut self.encodings)?;
        let size = self.encodings.len() / rows;
        let mut at = 0;
        for (session, &count) in sessions.iter_mut().zip(&self.frame_counts) {
            if count > 0 {
                session
                    .borrow_mut()
                    .accept_encodings(&self.encodings[at * size..(at + count) * size]);
                at += count;
            }
        }
        Ok(())
    }

    /// Ticks until no session has a step due.
    pub fn run_until_idle<S: BorrowMut<Session>>(
        &mut self,
        sessions: &mut [S],
        inference: &mut Inference,
    ) -> Result<(), ModelError> {
        while self.tick(sessions, inference)? > 0 {}
        Ok(())
    }
}
