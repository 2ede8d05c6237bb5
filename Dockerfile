# ffcomp server image: `docker compose up` runs a zenohd router and two compensation servers sharing a fleet.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY ffcomp ffcomp
COPY service service
COPY clients clients
COPY schemas schemas
COPY sim sim
COPY bench bench
RUN pip install --no-cache-dir . \
    # Compile the numba kernels once at build time so the first predict is fast.
    && python -c "import ffcomp.service.learners as L; [L.make(n, 6, 3).predict([0]*6) for n in ('lwpr','rls','sogp')]"
VOLUME ["/data"]
EXPOSE 7447/tcp
ENTRYPOINT ["ffcomp"]
CMD ["serve", "--mode", "peer", "--listen", "tcp/0.0.0.0:7447"]
