//! The gRPC codec of the `Learner` service: prost's, with [`crate::limits`] checked on
//! the bytes of every `RecordBatch` before it is decoded (`INVALID_ARGUMENT` beyond).

use std::any::TypeId;
use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

use crate::{limits, v1};

/// prost's codec plus the decoded-size check (see the module docs).
#[derive(Debug, Clone)]
pub struct BoundedCodec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for BoundedCodec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> Codec for BoundedCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = BoundedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::default().encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        BoundedDecoder {
            inner: ProstCodec::<T, U>::default().decoder(),
        }
    }
}

/// prost's decoder after the decoded-size check.
#[derive(Debug, Clone)]
pub struct BoundedDecoder<U> {
    inner: ProstDecoder<U>,
}

impl<U: Message + Default + 'static> Decoder for BoundedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        if TypeId::of::<U>() == TypeId::of::<v1::RecordBatch>() {
            use prost::bytes::Buf;
            // One message, contiguous (tonic buffers it whole before decoding).
            let n = buf.remaining();
            let bytes = buf.chunk();
            if bytes.len() >= n {
                limits::check_record_batch(&bytes[..n])
                    .map_err(|e| Status::invalid_argument(format!("RecordBatch: {e}")))?;
            }
        }
        self.inner.decode(buf)
    }
}
