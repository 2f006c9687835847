//! The learner and its actors as real processes: `cpl-learner serve` and
//! `cpl-actor run`, killed, restarted and fed bad input, observed only
//! from outside (the `Stats` service, the run folder, the exit codes).

mod support;

use std::time::{Duration, Instant};

use cpl_common::transport::grpc::proto as pb;
use cpl_common::transport::grpc::{GrpcClientOptions, get_stats};
use cpl_common::transport::{PROTOCOL_VERSION, RejectReason, TransportKind};
use support::procs::*;
use support::tmp;

/// Kills an actor over `via` beside a steady one over each transport.
fn a_killed_actor(via: TransportKind) {
    let name = format!("kill-actor-{via}");
    let root = tmp(&name);
    let shm = shm_name(&name);
    let (learner, url) = serve(&root, &["--shm", &shm], &[], "1");
    let target = |kind: TransportKind| match kind {
        TransportKind::Shm => vec!["--shm", shm.as_str()],
        _ => vec!["--learner", url.as_str()],
    };
    let mut doomed = actor(&root, "doomed", &target(via), &[]);
    let _steady_grpc = actor(&root, "steady-grpc", &target(TransportKind::Grpc), &[]);
    let _steady_shm = actor(&root, "steady-shm", &target(TransportKind::Shm), &[]);
    let s = wait_for(&url, "every actor delivering", &learner, |s| {
        ["doomed", "steady-grpc", "steady-shm"].iter().all(|n| actor_named(s, n).is_some_and(|a| a.episodes >= 3))
    });
    let doomed_id = actor_named(&s, "doomed").unwrap().id;
    assert_eq!(actor_named(&s, "doomed").unwrap().transport, Some(via));
    doomed.kill();
    let killed_at = Instant::now();
    let s = wait_for(&url, "the killed actor shown gone", &learner, |s| {
        s.actors.iter().any(|a| a.id == doomed_id && !a.alive)
    });
    assert!(killed_at.elapsed() < Duration::from_secs(30), "took {:?}", killed_at.elapsed());
    let updates = s.updates;
    wait_for(&url, "training to go on", &learner, |s| {
        s.updates > updates + 3 && s.actors.iter().filter(|a| a.alive).count() == 2
    });
    let _again = actor(&root, "doomed", &target(via), &[]);
    let s = wait_for(&url, "a restarted actor to join and deliver", &learner, |s| {
        s.actors.iter().any(|a| a.name == "doomed" && a.id != doomed_id && a.alive && a.episodes >= 1)
    });
    // Every episode the learner acknowledged is in its log: what the
    // killed actor delivered included.
    drop(learner);
    let log = logged(&root);
    let delivered: u64 = s.actors.iter().map(|a| a.episodes).sum();
    assert!(log.len() as u64 >= delivered, "{} logged, {delivered} acknowledged", log.len());
    let from_doomed = log.iter().filter(|e| e.origin.actor == doomed_id).count() as u64;
    let doomed_acked = s.actors.iter().find(|a| a.id == doomed_id).unwrap().episodes;
    assert_eq!(from_doomed, doomed_acked, "the killed actor's acknowledged episodes are all in the log");
}

#[test]
fn a_killed_grpc_actor_is_marked_gone_a_new_one_joins_and_nothing_acknowledged_is_lost() {
    a_killed_actor(TransportKind::Grpc);
}

#[test]
fn a_killed_shm_actor_is_marked_gone_a_new_one_joins_and_nothing_acknowledged_is_lost() {
    a_killed_actor(TransportKind::Shm);
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_log_and_its_actors_come_back() {
    let root = tmp("kill-learner");
    let shm = shm_name("kill-learner");
    let (mut learner, url) = serve(&root, &["--shm", &shm], &[], "1");
    let port = url.rsplit(':').next().unwrap().to_string();
    let _a = actor(&root, "a", &["--learner", &url], &[]);
    let _b = actor(&root, "b", &["--shm", &shm], &[]);
    let before = wait_for(&url, "checkpoints and episodes", &learner, |s| s.updates >= 15 && accepted(s) >= 20);
    learner.kill();
    // The newest weights broadcast before the kill, past the checkpoint's.
    let broadcast: u64 = std::fs::read_to_string(root.join("run").join("weights.version")).unwrap().trim().parse().unwrap();
    // The stats as of the kill may be a little behind; what was
    // acknowledged is at least what they counted.
    let acked_before = accepted(&before);
    // The same port, so the actors find it again by themselves.
    let cfg = config(&root);
    let addr = format!("127.0.0.1:{port}");
    let args = ["serve", "--config", cfg.to_str().unwrap(), "--grpc", &addr, "--shm", &shm, "--resume"];
    let _ = std::fs::remove_file(root.join("run").join("learner.url"));
    let learner = Proc::start("cpl-learner", &args, root.join("learner-2.log"), &[]);
    // From its start on, never behind a version its actors already hold.
    let first = wait_for(&url, "the resumed learner", &learner, |_| true);
    assert!(first.weights_version >= broadcast, "v{} after v{broadcast} (updates {})", first.weights_version, first.updates);
    wait_for(&url, "the actors back", &learner, |s| {
        ["a", "b"].iter().all(|n| actor_named(s, n).is_some_and(|a| a.alive && a.episodes >= 2))
    });
    assert!(learner.log().contains("resumed"), "{}", learner.log());
    // The resumed learner numbers its weights past what its actors hold,
    // and they take them.
    let s = wait_for(&url, "the actors on the new weights", &learner, |s| {
        ["a", "b"].iter().all(|n| actor_named(s, n).is_some_and(|a| a.playing_version > broadcast))
    });
    assert!(s.weights_version > broadcast, "{} after {broadcast}", s.weights_version);
    // What the actors resend after the restart was played with weights
    // the new session has not reached again yet: still welcome.
    let refused: u64 = s.rejected.iter().filter(|r| r.0 != RejectReason::Duplicate).map(|r| r.1).sum();
    assert_eq!(refused, 0, "{:?}\n{}", s.rejected, learner.log());
    // Everything acknowledged before the kill came back: from the
    // checkpoint's replay, or from the log after it.
    assert!(s.episodes >= acked_before, "resumed with {} episodes, {acked_before} were acknowledged", s.episodes);
    assert!(s.updates >= 15, "training went on from the checkpoint: {} updates", s.updates);
    let seqs: std::collections::HashSet<_> =
        logged(&root).iter().map(|e| (e.origin.incarnation, e.origin.seq)).collect();
    assert_eq!(seqs.len(), logged(&root).len(), "no episode was logged twice (resends were deduplicated)");
}

/// A stop is a stop: SIGTERM while three actors keep delivering to a
/// learner that is behind on its updates (one per step owed) ends the run
/// with no episode taken in without the updates it implies, and what they
/// delivered meanwhile is in the log, trained on when the run resumes.
#[test]
fn after_sigterm_no_episode_counts_without_the_updates_it_implies() {
    let root = tmp("sigterm");
    let per_step = 1.0;
    let cfg = config_with(&root, |c| {
        c.train.updates_per_step = per_step;
        c.run.checkpoint_every = 1_000_000;
    });
    let (mut learner, url) = serve_config(&root, &cfg, &[], &[], "1");
    let _actors: Vec<Proc> = (0..3).map(|i| actor(&root, &format!("a{i}"), &["--learner", &url], &[])).collect();
    wait_for(&url, "updates and a full queue", &learner, |s| s.updates >= 100 && accepted(s) >= 20);
    unsafe { libc::kill(learner.child.id() as i32, libc::SIGTERM) };
    assert!(learner.wait().success(), "{}", learner.log());
    let ckpt = root.join("run").join("checkpoint.safetensors");
    let sidecar = cpl_common::checkpoint::read_sidecar(&ckpt).unwrap();
    let state = cpl_learner::run_dir::LearnerState::of(&sidecar, &ckpt).unwrap();
    let p = &state.progress;
    // The loop takes an episode only when it owes no update, so at most the
    // last episode's steps (16) are not yet paid for.
    let owed = per_step * p.env_steps as f64 - p.updates as f64;
    assert!(owed <= 16.0 * per_step, "{} episodes, {} steps, {} updates: {owed} owed\n{}", p.episodes, p.env_steps, p.updates, learner.log());
    assert_eq!(state.curriculum.stage_episodes(), p.episodes, "stage 1 counts what was trained on");
    let logged = logged(&root).len() as u64;
    assert!(logged >= p.acknowledged && logged > p.episodes, "{logged} logged, {} acknowledged, {} taken in", p.acknowledged, p.episodes);
    // Resumed with no actor, the learner takes the rest of the log in, its
    // updates paid on the way.
    drop(_actors);
    let (mut learner, url) = serve_config(&root, &cfg, &["--resume"], &[], "2");
    wait_for(&url, "the logged episodes taken in", &learner, |s| s.episodes >= logged);
    unsafe { libc::kill(learner.child.id() as i32, libc::SIGTERM) };
    assert!(learner.wait().success(), "{}", learner.log());
    let sidecar = cpl_common::checkpoint::read_sidecar(&ckpt).unwrap();
    let p = cpl_learner::run_dir::LearnerState::of(&sidecar, &ckpt).unwrap().progress;
    let owed = per_step * p.env_steps as f64 - p.updates as f64;
    assert!(p.episodes >= logged && owed <= 16.0 * per_step, "{} episodes of {logged}, {} steps, {} updates", p.episodes, p.env_steps, p.updates);
}

/// A run folder has one owner: while a learner serves it, a second
/// `serve` on the same folder, to resume it or to start it over, is
/// refused at once with the owner's pid and host, and deletes nothing: the
/// first goes on and its log keeps every episode it acknowledged.
#[test]
fn a_second_learner_on_a_live_run_folder_is_refused_and_deletes_nothing() {
    let root = tmp("lock");
    let (learner, url) = serve(&root, &[], &[], "1");
    let _a = actor(&root, "a", &["--learner", &url], &[]);
    wait_for(&url, "episodes logged", &learner, |s| accepted(s) >= 10);
    let pid = format!("pid {}", learner.child.id());
    for (flag, session) in [("--resume", "2"), ("--fresh", "3")] {
        let cfg = config(&root);
        let args = ["serve", "--config", cfg.to_str().unwrap(), "--grpc", "127.0.0.1:0", flag];
        let mut second = Proc::start("cpl-learner", &args, root.join(format!("learner-{session}.log")), &[]);
        assert!(!second.wait().success(), "{flag}: {}", second.log());
        let log = second.log();
        assert!(log.contains("in use by another learner") && log.contains(&pid) && log.contains("on host"), "{flag}: {log}");
    }
    let before = accepted(&stats(&url));
    let s = wait_for(&url, "the first learner to go on", &learner, |s| accepted(s) > before);
    drop(learner);
    assert!(logged(&root).len() as u64 >= accepted(&s), "the first learner's log is whole");
}

/// Actors beyond `transport.max_actors` are refused at once, with the
/// reason, over either transport, and the actors in go on; names that are
/// too long or unprintable are refused at Join.
#[test]
fn actors_beyond_the_limit_and_bad_names_are_refused_with_the_reason() {
    let root = tmp("max-actors");
    let shm = shm_name("max-actors");
    let cfg = config_with(&root, |c| {
        c.transport.max_actors = 2;
        c.transport.actor_forget_secs = 3.0;
    });
    let (learner, url) = serve_config(&root, &cfg, &["--shm", &shm], &[], "1");
    let mut inside = [actor(&root, "in-shm", &["--shm", &shm], &[]), actor(&root, "in-grpc", &["--learner", &url], &[])];
    wait_for(&url, "two actors delivering", &learner, |s| s.actors.iter().filter(|a| a.alive && a.episodes > 0).count() == 2);
    for (name, target) in [("over-shm", ["--shm", shm.as_str()]), ("over-grpc", ["--learner", url.as_str()])] {
        let mut over = actor(&root, name, &target, &[]);
        let started = Instant::now();
        assert!(!over.wait().success(), "{name}: {}", over.log());
        let log = over.log();
        assert!(log.contains("at most 2") && log.contains("transport.max_actors"), "{name}: {log}");
        assert!(started.elapsed() < Duration::from_secs(30), "{name} took {:?}", started.elapsed());
    }
    let s = stats(&url);
    assert_eq!(s.actors.iter().filter(|a| a.alive).count(), 2, "{:?}", s.actors);
    runtime().block_on(async {
        let mut client = pb::learner_client::LearnerClient::connect(url.clone()).await.unwrap();
        for name in ["x".repeat(5 << 20), "bell\u{7}".to_string()] {
            let request = pb::JoinRequest { name, ..join_request(PROTOCOL_VERSION) };
            let refused = client.join(request).await.unwrap_err();
            assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
            assert!(refused.message().contains("actor name"), "{}", refused.message());
        }
    });
    // An actor gone for longer than actor_forget_secs leaves the table at
    // the next Join, so the table (and the stats) stay as small as the fleet.
    inside[1].kill();
    std::thread::sleep(Duration::from_secs(4));
    let _next = actor(&root, "next", &["--learner", &url], &[]);
    let s = wait_for(&url, "the next actor in", &learner, |s| actor_named(s, "next").is_some());
    let names: Vec<_> = s.actors.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["in-shm", "next"], "the killed actor is forgotten");
}

/// Stats are open to anyone, so they never carry what would let a client
/// join as another actor: its incarnation appears nowhere in the reply.
#[test]
fn stats_never_publish_an_actors_incarnation() {
    let root = tmp("incarnation");
    let (learner, url) = serve(&root, &[], &[], "1");
    let _a = actor(&root, "a", &["--learner", &url], &[]);
    wait_for(&url, "an actor delivering", &learner, |s| accepted(s) >= 2);
    let incarnation = logged(&root)[0].origin.incarnation;
    let reply = runtime().block_on(async {
        let mut client = pb::stats_client::StatsClient::connect(url.clone()).await.unwrap();
        client.get_stats(pb::GetStatsRequest::default()).await.unwrap().into_inner()
    });
    let text = format!("{reply:?}");
    assert!(text.contains("name: \"a\"") && !text.contains(&incarnation.to_string()), "{incarnation} in {text}");
}

/// Raw connections that never speak cannot starve the learner: each is
/// closed after the handshake timeout (5 s), at most 1,024 are held at
/// once, and stats and joins answer throughout (within the timeout, while
/// the slots are full).
#[test]
fn silent_connections_are_closed_and_the_learner_keeps_answering() {
    use std::io::Read;
    let root = tmp("silent");
    let (learner, url) = serve(&root, &[], &[], "1");
    let addr = url.trim_start_matches("http://").to_string();
    let mut silent: Vec<std::net::TcpStream> = (0..1500).filter_map(|_| std::net::TcpStream::connect(&addr).ok()).collect();
    assert!(silent.len() >= 1400, "{} connected", silent.len());
    let opened = Instant::now();
    // Meanwhile a real actor joins and delivers, and stats answer.
    let _a = actor(&root, "a", &["--learner", &url], &[]);
    wait_for(&url, "an actor delivering beside the silent sockets", &learner, |s| accepted(s) >= 2);
    assert!(opened.elapsed() < Duration::from_secs(30), "took {:?}", opened.elapsed());
    // Every silent one is closed by the server within the timeout and a little.
    for s in &mut silent {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut b = [0u8; 1];
        let closed = matches!(s.read(&mut b), Ok(0) | Err(_)) && opened.elapsed() < Duration::from_secs(15);
        assert!(closed, "a silent connection was still open after {:?}", opened.elapsed());
    }
    stats(&url);
}

fn join_request(protocol: u32) -> pb::JoinRequest {
    pb::JoinRequest { name: "raw".into(), incarnation: 77, protocol, obs_encoding: cpl_common::obs::ENCODING_VERSION }
}

#[test]
fn bad_messages_and_mismatched_actors_are_refused_with_reasons_and_the_learner_goes_on() {
    let root = tmp("bad-input");
    let (learner, url) = serve(&root, &[], &[], "1");
    let _good = actor(&root, "good", &["--learner", &url], &[]);
    wait_for(&url, "a good actor delivering", &learner, |s| accepted(s) >= 2);
    runtime().block_on(async {
        let mut client = pb::learner_client::LearnerClient::connect(url.clone()).await.unwrap();
        // Another protocol version: refused at Join, with the reason.
        let refused = client.join(join_request(PROTOCOL_VERSION + 1)).await.unwrap_err();
        assert_eq!(refused.code(), tonic::Code::FailedPrecondition, "{refused:?}");
        assert!(refused.message().contains("protocol version"), "{}", refused.message());
        let id = client.join(join_request(PROTOCOL_VERSION)).await.unwrap().into_inner().actor_id;
        let push = |body: Vec<u8>, seq: u64| pb::PushRequest {
            kind: Some(pb::push_request::Kind::Episode(pb::Episode {
                actor_id: id,
                incarnation: 77,
                seq,
                weights_version: 0,
                stage: 1,
                body,
            })),
        };
        let status = |msgs: Vec<pb::PushRequest>| {
            let mut c = client.clone();
            async move {
                let mut acks = c.push_episodes(tokio_stream::iter(msgs)).await.unwrap().into_inner();
                loop {
                    match acks.message().await {
                        Ok(Some(_)) => continue,
                        Ok(None) => panic!("the stream ended without an error"),
                        Err(s) => return s,
                    }
                }
            }
        };
        // Bytes that do not decode as an episode.
        let s = status(vec![push(vec![1, 2, 3], 0)]).await;
        assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
        assert!(s.message().contains("malformed"), "{}", s.message());
        // An episode that decodes but is not for this run: a 5x5 world
        // with 3 agents in a run of 8x8 worlds.
        let inst = cpl_common::WorldSpec { width: 5, height: 5, density: 0.0, agents: 3 }
            .generate(&mut cpl_common::Rng::new(1))
            .unwrap();
        let mut env = cpl_common::Env::new(&inst, 2);
        let mut rec = cpl_common::episode::EpisodeRecorder::new(&env, 0, 1);
        let stay = [cpl_common::Action::Stay; 3];
        while !env.is_done() {
            let step = env.step(&stay);
            rec.record(&stay, &env, step.team_reward);
        }
        let mut body = Vec::new();
        cpl_common::codec::encode_episode(&rec.finish(&env), &mut body);
        let s = status(vec![push(body, 1)]).await;
        assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
        assert!(s.message().contains("agents"), "{}", s.message());
        // Episodes that fit this run (8x8, one agent in stage 1) but claim
        // what the rules do not give: a huge finite reward (which once
        // made the next loss NaN and killed the run), and no steps at all
        // (which once counted toward the stage budget).
        let lone = |starts: (u32, u32), goals: (u32, u32)| {
            let inst = cpl_common::Instance::from_xy(cpl_common::Grid::open(8, 8), &[starts], &[goals]);
            let mut env = cpl_common::Env::new(&inst, 16);
            let mut rec = cpl_common::episode::EpisodeRecorder::new(&env, 0, 1);
            while !env.is_done() {
                let step = env.step(&[cpl_common::Action::Stay]);
                rec.record(&[cpl_common::Action::Stay], &env, step.team_reward);
            }
            rec.finish(&env)
        };
        let mut huge = lone((0, 0), (5, 5));
        huge.rewards[3] = 3e38;
        for (episode, seq, words) in [(huge, 3, "rewards at step 3"), (lone((2, 2), (2, 2)), 4, "no steps")] {
            let mut body = Vec::new();
            cpl_common::codec::encode_episode(&episode, &mut body);
            let s = status(vec![push(body, seq)]).await;
            assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
            assert!(s.message().contains(words), "{}", s.message());
        }
        // A message that is no PushRequest at all: field 1 (the episode)
        // holding bytes that do not decode. Refused and counted, not a
        // quiet end of the stream.
        #[derive(Clone, PartialEq, prost::Message)]
        struct Junk {
            #[prost(bytes = "vec", tag = "1")]
            episode: Vec<u8>,
        }
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.unwrap();
        let mut raw = tonic::client::Grpc::new(channel);
        raw.ready().await.unwrap();
        let path = tonic::codegen::http::uri::PathAndQuery::from_static("/cpl.v1.Learner/PushEpisodes");
        let junk = tokio_stream::iter(vec![Junk { episode: vec![0xff; 7] }]);
        let codec = tonic_prost::ProstCodec::<Junk, pb::Ack>::default();
        let mut acks = raw.streaming(tonic::Request::new(junk), path, codec).await.unwrap().into_inner();
        let s = loop {
            match acks.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("an undecodable message ended the stream without an error"),
                Err(s) => break s,
            }
        };
        assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
        assert!(s.message().contains("does not decode"), "{}", s.message());
        // Far over the learner's size limit.
        let s = status(vec![push(vec![0; 20 << 20], 2)]).await;
        assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s:?}");
    });
    let before = stats(&url);
    let by = |r: RejectReason| before.rejected.iter().find(|x| x.0 == r).map_or(0, |x| x.1);
    assert!(by(RejectReason::Malformed) >= 4 && by(RejectReason::Mismatch) >= 1, "{:?}", before.rejected);
    assert!(by(RejectReason::Oversized) >= 1, "{:?}", before.rejected);
    wait_for(&url, "the learner to go on", &learner, |s| accepted(s) > accepted(&before) && s.updates > before.updates);
}

#[test]
fn a_token_guards_the_learner_but_not_its_stats() {
    let root = tmp("token");
    let (learner, url) = serve(&root, &[], &[("CPL_TOKEN", "sesame")], "1");
    // Stats and health answer without it.
    stats(&url);
    assert!(cpl_common::transport::grpc::check_health(&url, "", &GrpcClientOptions::default()).unwrap());
    let mut stranger = actor(&root, "stranger", &["--learner", &url], &[("CPL_TOKEN", "")]);
    let status = stranger.wait();
    assert!(!status.success());
    assert!(stranger.log().to_lowercase().contains("unauthenticated"), "{}", stranger.log());
    let wrong = root.join("wrong.token");
    std::fs::write(&wrong, "open barley\n").unwrap();
    let mut guesser = actor(&root, "guesser", &["--learner", &url, "--token-file", wrong.to_str().unwrap()], &[]);
    assert!(!guesser.wait().success());
    let _friend = actor(&root, "friend", &["--learner", &url], &[("CPL_TOKEN", "sesame")]);
    wait_for(&url, "the actor with the token delivering", &learner, |s| {
        actor_named(s, "friend").is_some_and(|a| a.episodes >= 1)
    });
    assert!(stats(&url).actors.iter().all(|a| a.name == "friend"));
}

#[test]
fn tls_with_a_certificate_the_test_makes() {
    let root = tmp("tls");
    let key = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, pem) = (root.join("cert.pem"), root.join("key.pem"));
    std::fs::write(&cert, key.cert.pem()).unwrap();
    std::fs::write(&pem, key.signing_key.serialize_pem()).unwrap();
    let tls = ["--tls-cert", cert.to_str().unwrap(), "--tls-key", pem.to_str().unwrap()];
    let (learner, url) = serve(&root, &tls, &[], "1");
    assert!(url.starts_with("https://"), "{url}");
    let url = url.replace("127.0.0.1", "localhost");
    let _a = actor(&root, "secure", &["--learner", &url, "--tls-ca", cert.to_str().unwrap()], &[]);
    let opts = GrpcClientOptions { tls_ca_pem: Some(cert.clone()), ..GrpcClientOptions::default() };
    let deadline = Instant::now() + PATIENCE;
    loop {
        let s = get_stats(&url, &opts).expect("stats over TLS");
        if actor_named(&s, "secure").is_some_and(|a| a.episodes >= 1 && a.transport == Some(TransportKind::Grpc)) {
            break;
        }
        assert!(Instant::now() < deadline, "no episode over TLS; learner log:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(100));
    }
    // A client that does not trust the certificate gets nowhere.
    assert!(get_stats(&url, &GrpcClientOptions::default()).is_err());
}

fn raw_shm_verdict(run: &str, bytes: &[u8]) -> cpl_common::transport::Verdict {
    cpl_common::transport::shm::send_raw_episode(run, bytes, PATIENCE).expect("a verdict for raw bytes")
}

#[test]
fn bad_episodes_over_shared_memory_are_dropped_and_counted_and_the_learner_goes_on() {
    use cpl_common::transport::Verdict;
    let root = tmp("bad-shm");
    let shm = shm_name("bad-shm");
    let (learner, url) = serve(&root, &["--shm", &shm], &[], "1");
    let _good = actor(&root, "good", &["--shm", &shm], &[]);
    let s = wait_for(&url, "a good actor delivering", &learner, |s| accepted(s) >= 2);
    let id = actor_named(&s, "good").unwrap().id;
    let mut garbage = id.to_le_bytes().to_vec();
    garbage.extend_from_slice(&[0xff; 40]);
    let v = raw_shm_verdict(&shm, &garbage);
    assert!(matches!(v, Verdict::Rejected { reason: RejectReason::Malformed, .. }), "{v:?}");
    // Well-formed but impossible: an agent that jumps two cells.
    let inst = cpl_common::WorldSpec { width: 8, height: 8, density: 0.0, agents: 1 }
        .generate(&mut cpl_common::Rng::new(3))
        .unwrap();
    let mut env = cpl_common::Env::new(&inst, 4);
    let mut rec = cpl_common::episode::EpisodeRecorder::new(&env, 0, 1);
    let step = env.step(&[cpl_common::Action::Stay]);
    rec.record(&[cpl_common::Action::Stay], &env, step.team_reward);
    let mut ep = rec.finish(&env);
    let start = ep.positions[0];
    ep.positions[1] = if start % 8 < 6 { start + 2 } else { start - 2 };
    // Its incarnation is no one's to know but the actor's and the learner's:
    // the test reads it from the learner's own log.
    let incarnation = logged(&root).iter().find(|e| e.origin.actor == id).unwrap().origin.incarnation;
    let e = cpl_common::transport::Envelope {
        origin: cpl_common::transport::Origin { actor: id, incarnation, seq: 1 << 40 },
        episode: ep,
    };
    let mut bytes = Vec::new();
    e.encode(&mut bytes);
    let v = raw_shm_verdict(&shm, &bytes);
    assert!(
        matches!(&v, Verdict::Rejected { reason: RejectReason::Malformed, detail } if detail.contains("agent 0")),
        "{v:?}"
    );
    let before = stats(&url);
    let malformed = before.rejected.iter().find(|r| r.0 == RejectReason::Malformed).unwrap().1;
    assert_eq!(malformed, 2, "{:?}", before.rejected);
    wait_for(&url, "the learner to go on", &learner, |s| accepted(s) > accepted(&before));
}

/// Garbage where the run's join and weights services keep their iceoryx2
/// static config (as a crash or a full disk might leave it) is removed at
/// the learner's start, each file named in a warning; the learner serves,
/// and an actor joins over shared memory and delivers.
#[test]
fn damaged_iceoryx2_service_files_are_removed_at_start_and_reported() {
    use cpl_common::transport::shm::{MessagingPattern, service_file};
    use std::os::unix::fs::PermissionsExt;
    let root = tmp("damaged-shm");
    let shm = shm_name("damaged-shm");
    let mut damaged = Vec::new();
    for (service, pattern) in [("join", MessagingPattern::RequestResponse), ("weights", MessagingPattern::PublishSubscribe)] {
        let file = service_file(&shm, service, pattern).unwrap();
        std::fs::create_dir_all(file.parent().unwrap()).unwrap();
        std::fs::write(&file, b"\x00not a service config\xff\xfe").unwrap();
        // Finished-looking, as iceoryx2 leaves its own (read-only).
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o400)).unwrap();
        damaged.push(file);
    }
    let (learner, url) = serve(&root, &["--shm", &shm], &[], "1");
    let _actor = actor(&root, "a", &["--shm", &shm], &[]);
    wait_for(&url, "the shm actor delivering", &learner, |s| accepted(s) >= 3);
    let log = learner.log();
    for file in &damaged {
        assert!(log.contains("was damaged") && log.contains(&format!("removed {}", file.display())), "{log}");
    }
}

/// Garbage in a service's dynamic segment (the shared memory iceoryx2 maps
/// and trusts; it crashed both sides with SIGSEGV): the learner's probe, a
/// child that opens the services first, crashes in its place, and the
/// learner removes the damaged services' files, names them, and serves; an
/// actor joins over shared memory and delivers. Then the actor's side: an
/// actor started first beside a damaged episodes service reports and
/// removes it, and delivers once a learner comes.
///
/// No dead node may point at a damaged segment while it exists: every
/// iceoryx2 process on the host removes dead nodes from their services,
/// which maps the segment, so other tests' processes would crash. So the
/// segment outlives its learner by a frozen actor (SIGSTOP) that keeps the
/// services open, and the learner stops with SIGTERM; the frozen actor is
/// killed only after the repair has removed the damaged files.
#[test]
fn a_damaged_dynamic_segment_is_found_by_a_probe_and_the_services_made_anew() {
    use cpl_common::transport::shm::{MessagingPattern, dynamic_segment};
    let root = tmp("damaged-segment");
    let shm = shm_name("damaged-segment");
    let signal = |p: &Proc, sig| unsafe { libc::kill(p.child.id() as i32, sig) };
    // Stops `learner` with SIGTERM while `holder`, frozen, keeps the
    // services, then writes garbage past the version stamp of `service`'s
    // dynamic segment, which it returns.
    let damage = |learner: &mut Proc, holder: &Proc, service: &str| {
        signal(holder, libc::SIGSTOP);
        signal(learner, libc::SIGTERM);
        learner.wait();
        let segment = dynamic_segment(&shm, service, MessagingPattern::RequestResponse)
            .unwrap()
            .unwrap_or_else(|| panic!("the {service} service's dynamic segment, kept by the frozen actor"));
        // The first 8 bytes are iceoryx2's version stamp: garbage there is
        // refused as a version mismatch; past it, iceoryx2 trusts what it reads.
        let mut bytes = std::fs::read(&segment).unwrap();
        bytes[8..].fill(0xa5);
        std::fs::write(&segment, bytes).unwrap();
        segment
    };
    let (mut learner, url) = serve(&root, &["--shm", &shm], &[], "1");
    let mut first = actor(&root, "first", &["--shm", &shm], &[]);
    wait_for(&url, "the shm actor delivering", &learner, |s| accepted(s) >= 3);
    let segment = damage(&mut learner, &first, "join");
    let (mut learner, url) = serve(&root, &["--shm", &shm, "--resume"], &[], "2");
    // Once the repair is done (the services are up): an actor's probe racing
    // the learner's could see its half-made services.
    let deadline = Instant::now() + PATIENCE;
    while !learner.log().contains("actors on this host join with") {
        assert!(Instant::now() < deadline, "the learner never served shm:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut second = actor(&root, "second", &["--shm", &shm], &[]);
    wait_for(&url, "an shm actor delivering after the repair", &learner, |s| {
        actor_named(s, "second").is_some_and(|a| a.episodes >= 2)
    });
    let log = learner.log();
    assert!(log.contains("services are damaged") && log.contains(&segment.display().to_string()), "{log}");
    first.kill();
    let segment = damage(&mut learner, &second, "episodes");
    let third = actor(&root, "third", &["--shm", &shm], &[]);
    let deadline = Instant::now() + PATIENCE;
    while !third.log().contains("services are damaged") {
        assert!(Instant::now() < deadline, "the actor never reported the damage:\n{}", third.log());
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(third.log().contains(&segment.display().to_string()), "{}", third.log());
    second.kill();
    let (learner, url) = serve(&root, &["--shm", &shm, "--resume"], &[], "3");
    wait_for(&url, "the actor that found the damage delivering", &learner, |s| {
        actor_named(s, "third").is_some_and(|a| a.episodes >= 2)
    });
}
