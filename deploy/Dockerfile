# The cpl image: both binaries and nothing else. Built FROM scratch out of a
# context that build-images.sh fills (the binaries, the shared libraries
# `ldd` lists, /etc/passwd and /etc/group), so it needs no registry.
FROM scratch
COPY rootfs/ /
# The run folders' home belongs to the unprivileged user (a named volume
# mounted there starts as a copy of it, ownership included).
COPY --chown=10001:10001 state/ /
USER 10001:10001
WORKDIR /var/lib/cpl
ENV PATH=/usr/local/bin RUST_LOG=info
# An explicit stop signal: with it, a `docker kill` of another signal keeps
# the restart policy (moby sets ExitOnNext only for the stop signal).
STOPSIGNAL SIGTERM
ENTRYPOINT []
CMD ["cpl-learner", "--help"]
