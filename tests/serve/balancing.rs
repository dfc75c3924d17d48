//! A channel over every address a name resolves to (`dns:///`, a headless Service's pods): calls
//! spread over the daemons and follow the resolution as replicas come and go.

use super::*;
use cknet::serve::pb::cknet_client::CknetClient;
use std::sync::{Arc, Mutex};

#[tokio::test]
async fn a_resolved_channel_spreads_calls_over_every_address_and_follows_the_resolution() {
    // Two daemons told apart by their models: only the plannable one has a read-out.
    let plain = start(ServeOptions::default()).await;
    let plannable = common::start_model(common::plannable_model(), ServeOptions::default()).await;
    let resolved = Arc::new(Mutex::new(vec![plain.addr, plannable.addr]));
    let lookup = resolved.clone();
    let channel = cknet::client::connect_resolved(
        move || {
            let addrs = lookup.lock().unwrap().clone();
            async move { Ok(addrs) }
        },
        Duration::from_millis(50),
    )
    .await
    .unwrap();
    let client = CknetClient::new(channel);
    let answered_by = |n: usize| {
        let mut client = client.clone();
        async move {
            let mut by_plannable = 0;
            for _ in 0..n {
                let info = client
                    .get_model_info(pb::GetModelInfoRequest::default())
                    .await
                    .unwrap()
                    .into_inner();
                by_plannable += usize::from(info.readout.is_some());
            }
            (n - by_plannable, by_plannable)
        }
    };
    let (a, b) = answered_by(60).await;
    assert!(a > 0 && b > 0, "calls spread: {a} / {b}");
    // The name now resolves to the plannable daemon alone: once resolved again, every call goes there.
    *resolved.lock().unwrap() = vec![plannable.addr];
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(answered_by(30).await, (0, 30));
    // An empty answer keeps the last addresses.
    resolved.lock().unwrap().clear();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(answered_by(10).await, (0, 10));
    drop(client);
    plain.shutdown().await;
    plannable.shutdown().await;
}
