openapi: 3.1.0
info:
  title: ablation-planner
  version: 0.1.0
  summary: Planning service for robotic laser surgery.
  description: |
    Plans laser-ablation sequences for tissue volumes (2-D profiles and 3-D surfaces) and
    steers them cut by cut against the measured result, after *Sampling-Based Model
    Predictive Control for Volumetric Ablation in Robotic Laser Surgery*.

    - **Plan jobs** (`/v1/jobs`) run on a bounded pool of worker threads. A job is
      persisted before `202 Accepted` leaves and survives a restart: finished jobs keep
      their results, queued or running ones run again (plans are deterministic by seed).
    - **Feedback sessions** (`/v1/sessions`) are the step-by-step interface a robot drives:
      post the measured surface after each cut, get the next cut (or `done`). A session with
      a simulated `plant` is stepped with `/advance` instead.
    - **Simulate** (`/v1/simulate`) is the forward model; **scenarios** are the canonical
      problems.

    Units everywhere: lengths mm, angles rad, power W, time s, energy J, beta J/mm^3,
    phi J/mm^2. Real numbers beyond +-1e9 are refused (422) anywhere in a body (seeds and
    counts excepted): nothing physical comes near, and past it the model overflows. Errors are RFC 9457 `application/problem+json`; validation errors name each
    bad field in `errors`.

    **Access.** When the service runs with API keys (`--api-keys-file`, lines
    `name:scope:sha256-hex-of-key`, and/or the single `--api-key`, an admin key named
    `admin`), every `/v1` route and `/metrics` needs `Authorization: Bearer KEY`; 401
    (with `WWW-Authenticate: Bearer`) without a known key, 403 when the key's scope does not
    allow the call: `read` allows GET and HEAD, `submit` also jobs, sessions, imports and
    simulate (cancelling, stepping and deleting only its own jobs and sessions), `admin`
    everything, including others' jobs and sessions and `GET /v1/audit`. `/healthz`,
    `/readyz`, `/openapi.yaml`, the UI's pages (`/`, `/jobs`, `/jobs/{id}`,
    `/sessions/{id}`) and its static files are public. Jobs and sessions
    record the submitting key's name as `submitted_by`. Without any key the service is
    open: every route (the audit log included) answers without `Authorization`, and
    `submitted_by` is null. With `--rate-limit N` a key (a caller without a valid key: its
    client IP) may make N requests a second (burst N); beyond it 429 with `Retry-After`.

    **Headers.** Every `/v1` answer carries `Cache-Control: no-store`; every answer
    `X-Content-Type-Options: nosniff`, `Referrer-Policy: no-referrer` and
    `X-Frame-Options: DENY`; pages and static files a `Content-Security-Policy`
    (`default-src 'self'`, inline scripts only by hash, `frame-ancestors 'none'`).
  license:
    name: MIT
    identifier: MIT
servers:
  - url: /
tags:
  - name: jobs
    description: Plan jobs on the worker pool.
  - name: sessions
    description: Step-by-step feedback sessions.
  - name: catalog
    description: The forward model and the canonical scenarios.
  - name: imaging
    description: NIfTI label maps and DICOM RT Structure Sets in, NIfTI label volumes out.
  - name: ops
    description: Health, readiness, metrics, this document, the web page.
security:
  - {}
  - bearer: []

paths:
  /v1/jobs:
    post:
      tags: [jobs]
      operationId: submitJob
      summary: Submit a plan job
      description: |
        The body is the job of `ablation-planner plan`. The job is validated (422 names
        every bad field), sized (422 `work-limit` naming the field to lower when its
        estimated peak memory is over `--max-job-memory`), committed to the store, and
        queued. Its plan stops at `deadline_s` (capped by `--max-job-s`) with its best plan
        so far: `succeeded`, `stats.stop_reason: deadline`. Send an `Idempotency-Key` to
        make retries safe: the same key with the same body answers the same job (with
        `Idempotent-Replayed: true`); the same key with another body is 422.
      parameters:
        - $ref: '#/components/parameters/IdempotencyKey'
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/PlanJob'}
            examples:
              square-well:
                value: {scenario: square-well, planner: {kind: graph-search, k_f: 2000, max_rounds: 3}, seed: 1}
      responses:
        '202':
          description: Accepted and queued (or the earlier job of this Idempotency-Key).
          headers:
            Location:
              description: The job resource.
              schema: {type: string}
            Idempotent-Replayed:
              description: '`true` when the answer is an earlier job of this Idempotency-Key.'
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '429': {$ref: '#/components/responses/QueueFull'}
        '503': {$ref: '#/components/responses/Unavailable'}
    get:
      tags: [jobs]
      operationId: listJobs
      summary: List jobs, newest first
      parameters:
        - name: state
          in: query
          schema: {$ref: '#/components/schemas/JobState'}
        - name: limit
          in: query
          schema: {type: integer, minimum: 1, maximum: 500, default: 50}
        - name: cursor
          in: query
          description: '`next_cursor` of the previous page.'
          schema: {type: string, pattern: '^[1-9][0-9]{0,17}$'}
      responses:
        '200':
          description: A page of jobs.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/JobPage'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: getJob
      summary: Job status and progress
      responses:
        '200':
          description: The job.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}
    delete:
      tags: [jobs]
      operationId: cancelJob
      summary: Cancel a job
      description: |
        A queued job is cancelled at once (its result is the empty plan); a running one
        stops within about a second and keeps the best plan found so far as its result
        (`stats.stop_reason` = `cancelled`). Cancelling a cancelled job answers it again;
        a succeeded or failed job is 409.
      responses:
        '200':
          description: Cancelled.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '202':
          description: Running; asked to stop (`cancel_requested` is true).
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/result:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: getJobResult
      summary: The plan of a finished job
      description: Available once the job has succeeded or was cancelled; 409 before, and for a failed job.
      responses:
        '200':
          description: The plan, as `ablation-planner plan` prints it.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/PlanResult'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/request:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: getJobRequest
      summary: The body the job was submitted with
      description: The stored `PlanJob` (its `scenario` or whole `problem`, planner, control, seed), so that a client can draw the result on its problem.
      responses:
        '200':
          description: The request.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/PlanJob'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/export.nii.gz:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs, imaging]
      operationId: exportJobNifti
      summary: A finished job's result as a NIfTI-1 label volume
      description: |
        For a job whose problem carries a planning `frame` (an imported problem): the result on
        the frame as a gzipped NIfTI-1 label volume in patient space (RAS affine, sform and
        qform code 2, mm): 1 removed, 2 target left, 3 overcut, 0 elsewhere. 409 until the job
        has finished; 422 for a problem without a frame.
      parameters:
        - name: dz
          in: query
          required: false
          description: Voxel height along the frame's w, mm (default the grid's x cell).
          schema: {type: number, exclusiveMinimum: 0, maximum: 1000}
      responses:
        '200':
          description: The label volume (`.nii.gz`).
          content:
            application/gzip:
              schema: {type: string, format: binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/export.rtstruct.dcm:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs, imaging]
      operationId: exportJobRtstruct
      summary: A finished job's result as a DICOM RT Structure Set
      description: |
        For a job planned on an imported problem (one that carries `frame` and `source`): the
        ROIs `planned removal`, `target left` and `overcut` (labels 1-3 of the NIfTI export) as
        CLOSED_PLANAR contours on the source's planes (a structure set: its target's planes,
        continued at their spacing; a label map: its k-slices), then a structure set's
        imported target and avoid ROIs unchanged; the source's frame of reference, patient and
        study attributes; new series and SOP instance UIDs (the same on every download of the
        same job). 409 until the job has finished, and for a job not planned on an imported
        problem (the problem+json says why).
      parameters:
        - name: dz
          in: query
          required: false
          description: Voxel height of the label volume the regions are taken from, along the frame's w, mm (default the grid's x cell).
          schema: {type: number, exclusiveMinimum: 0, maximum: 1000}
      responses:
        '200':
          description: The RT Structure Set (a DICOM Part 10 file, explicit VR little endian).
          content:
            application/dicom:
              schema: {type: string, format: binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/export.seg.dcm:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs, imaging]
      operationId: exportJobSeg
      summary: A finished job's result as a DICOM Segmentation
      description: |
        For a job planned on an imported problem: a binary Segmentation on the NIfTI export's
        voxel grid, one segment per label (1 planned removal, 2 target left, 3 overcut), one
        frame per segment and slice along the frame's w, in the source's frame of reference
        with its patient and study attributes. It references no source images (a label map or
        structure set has none). 409 until the job has finished, and for a job not planned on
        an imported problem.
      parameters:
        - name: dz
          in: query
          required: false
          description: Voxel height of the label volume the regions are taken from, along the frame's w, mm (default the grid's x cell).
          schema: {type: number, exclusiveMinimum: 0, maximum: 1000}
      responses:
        '200':
          description: The Segmentation (a DICOM Part 10 file, explicit VR little endian).
          content:
            application/dicom:
              schema: {type: string, format: binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/jobs/{id}/events:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: jobEvents
      summary: Server-sent events of a job
      description: |
        `event: state` at once and on every change of state, `event: progress` while it runs
        (at most ten a second); each `data` is the job resource. The stream ends after the
        `state` event of a finished job.
      responses:
        '200':
          description: An event stream.
          content:
            text/event-stream:
              schema:
                type: object
                description: One event; `data` is the job resource as JSON.
                required: [event, id, data]
                properties:
                  event: {enum: [state, progress]}
                  id: {type: string, pattern: '^[0-9]+$'}
                  data:
                    type: string
                    contentMediaType: application/json
                    contentSchema: {$ref: '#/components/schemas/Job'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}

  /v1/sessions:
    post:
      tags: [sessions]
      operationId: createSession
      summary: Start a feedback session
      description: |
        Plans from the initial surface and answers the first `next_cut`. Without `plant`,
        post the measured surface after each cut to `/observations`; with `plant`, step it
        with `/advance`.
        The request is sized first (422 `work-limit` when over `--max-job-memory`). Every
        decision (this one and each step's) re-plans for at most `--max-step-s`: past it the
        answer is the first cut of the best plan found so far, or, when that plan improves
        nothing, the session ends with `reason: deadline`.
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/SessionRequest'}
            examples:
              square-well:
                value: {scenario: square-well, planner: {kind: graph-search, k_f: 2000}, seed: 1}
      responses:
        '201':
          description: The session, with its first `next_cut`.
          headers:
            Location:
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Session'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/sessions/{id}:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    get:
      tags: [sessions]
      operationId: getSession
      summary: A session, its summary and its last step
      responses:
        '200':
          description: The session with `last_step` and `steps_total`; the steps are paged at `links.steps`.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Session'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}
    delete:
      tags: [sessions]
      operationId: deleteSession
      summary: Delete a session
      responses:
        '204':
          description: Deleted.
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/sessions/{id}/steps:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    get:
      tags: [sessions]
      operationId: listSessionSteps
      summary: A session's steps, in order, a page at a time
      parameters:
        - name: limit
          in: query
          description: Steps per page (default 50).
          schema: {type: integer, minimum: 1, maximum: 500, default: 50}
        - name: after
          in: query
          description: The step number to start after (default 0, the first step).
          schema: {type: integer, minimum: 0, maximum: 4294967295, default: 0}
      responses:
        '200':
          description: Up to `limit` steps after `after`; `next` is the URL of the next page, null on the last.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/StepPage'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/sessions/{id}/observations:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    post:
      tags: [sessions]
      operationId: observeSession
      summary: Report the surface measured after the last `next_cut`
      description: |
        Answers the metrics of the observed state and the next cut, or `done: true` with the
        reason. With `observe_every` the session answers a batch, `next_cuts`, to execute
        before observing. Give `step` (cuts executed including these) to make retries safe: a step
        already recorded is answered again instead of being counted twice. 409 when the
        session is done, is driven by its plant, or `step` does not follow.
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/Observation'}
      responses:
        '200':
          description: The step.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Step'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/sessions/{id}/advance:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    post:
      tags: [sessions]
      operationId: advanceSession
      summary: Execute the next cut on the session's simulated plant
      description: Executes `next_cut` (every cut of `next_cuts`) on the plant, observes it (with the plant's noise) and answers as an observation does. 409 for a session without a plant or one that is done. Takes no body.
      responses:
        '200':
          description: The step.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Step'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409': {$ref: '#/components/responses/Conflict'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/simulate:
    post:
      tags: [catalog]
      operationId: simulate
      summary: The forward model (the `simulate` CLI)
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/SimulateRequest'}
            examples:
              one-cut:
                value: {scenario: square-well, cuts: [{x: 0, theta_x: 0.2, power: 9}]}
      responses:
        '200':
          description: The surface after the cuts, in grid order, and its metrics.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/SimulateResult'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/imports:
    post:
      tags: [imaging]
      operationId: importImage
      summary: A NIfTI-1 label map or a DICOM RT Structure Set becomes a planning problem
      description: |
        The file's target labels (NIfTI integers, or RTSTRUCT ROI names or numbers) become the
        tissue to remove and its avoid labels the floor, on a planning frame in patient LPS mm
        (docs/model.md 7). The answer's `problem` is ready to submit as a job; `import`
        reports the frame and grid used, the frame of reference the DICOM exports will name,
        the volumes, unreachable columns and warnings. An RT Structure Set's patient and study
        attributes go only into `problem.source.attributes` (for the DICOM exports of the
        job), never into the report, a message or a log line.

        The body is one of two, by its Content-Type: an upload (`multipart/form-data`), or
        (`application/json`) the UIDs of a series in the PACS `--dicomweb-url` names, which
        the service fetches by WADO-RS (after a QIDO-RS query for its modality) and imports
        as an upload of the same file: the same options, the same answer. A server without
        `--dicomweb-url`, UIDs that are not UIDs, a series the PACS does not hold, or one
        that is not a single RT Structure Set (a SEG, a CT series) is a 422 naming the
        field (`dicomweb`, `dicomweb.study`, `dicomweb.series`); a series over
        `--body-limit` is a 413; a PACS that does not answer or answers an error is a 502
        saying what it said.
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/DicomwebImport'}
            examples:
              from-the-pacs:
                value: {dicomweb: {study: '1.2.826.0.1.3680043.8.498.2', series: '1.2.826.0.1.3680043.8.498.3'}, options: {target: [GTV]}}
          multipart/form-data:
            schema:
              type: object
              required: [file, options]
              properties:
                file: {type: string, format: binary, description: '.nii, .nii.gz or an RTSTRUCT .dcm'}
                options:
                  type: string
                  description: 'The import options as JSON: {target, avoid?, frame?, grid?, floor_margin?, avoid_margin?, tissue?, laser?, frame_of_reference_uid?}; frame_of_reference_uid names the frame of reference of the images a label map was drawn on, for the DICOM exports'
      responses:
        '200':
          description: The problem and the import report.
          content:
            application/json:
              schema:
                type: object
                required: [problem, import]
                properties:
                  problem: {$ref: '#/components/schemas/ProblemSpec'}
                  import: {type: object}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '502': {$ref: '#/components/responses/BadGateway'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/imports/inspect:
    post:
      tags: [imaging]
      operationId: inspectImage
      summary: The labels or ROIs an image file holds, before it is imported
      description: |
        The same form as `/v1/imports` without `options` (a part `options` is ignored): a
        NIfTI-1 label map answers its non-zero labels with their voxel counts, an RT Structure
        Set its ROIs (number, name, contours). A client offers them as `target` and `avoid`.
        Nothing is kept; patient identifiers are never read.
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [file]
              properties:
                file: {type: string, format: binary, description: '.nii, .nii.gz or an RTSTRUCT .dcm'}
      responses:
        '200':
          description: What the file holds.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Inspection'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMediaType'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/scenarios:
    get:
      tags: [catalog]
      operationId: listScenarios
      summary: The canonical scenarios
      responses:
        '200':
          description: Every scenario.
          content:
            application/json:
              schema:
                type: object
                required: [scenarios]
                properties:
                  scenarios:
                    type: array
                    items: {$ref: '#/components/schemas/ScenarioInfo'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/defaults:
    get:
      tags: [catalog]
      operationId: defaults
      summary: What each optional request field is when left out
      description: |
        Read from the constants the service applies, so the UI and the docs show them
        without copies; the `default` keywords of the schemas here are tested against it.
        A default that depends on the problem (the graph planner's `theta_max` is the
        laser's `max_angle`; `observe_every`) is not listed. `paging` gives each list's
        default and largest `limit`.
      responses:
        '200':
          description: The defaults, by their place in a request.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Defaults'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/scenarios/{name}:
    parameters:
      - name: name
        in: path
        required: true
        schema: {type: string}
        example: square-well
    get:
      tags: [catalog]
      operationId: getScenario
      summary: A scenario's problem
      description: The problem JSON (what `ablation-planner scenario NAME` prints); it can be sent back as `problem`.
      responses:
        '200':
          description: The problem.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/ProblemSpec'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /v1/audit:
    get:
      tags: [ops]
      operationId: listAudit
      summary: The audit log, oldest first (admin keys)
      description: |
        Who (the key's name, null without keys; the client's IP) did what (`submit_job`,
        `cancel_job`, `create_session`, `observe_session`, `advance_session`,
        `delete_session`, `import`) to which id, when, and the HTTP status it got. Calls
        refused for their scope (403) are recorded; 401 and 429 are not (they are counted
        in `/metrics`). Oldest first; follow `next` for the next page. Needs an admin key
        when keys are configured; open like every route without keys.
      parameters:
        - name: limit
          in: query
          schema: {type: integer, minimum: 1, maximum: 1000, default: 100}
        - name: after
          in: query
          description: The `seq` of the last entry of the previous page (what `next` carries).
          schema: {type: integer, minimum: 0, maximum: 999999999999999999}
      responses:
        '200':
          description: A page of entries.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/AuditPage'}
        '400': {$ref: '#/components/responses/BadRequest'}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /healthz:
    get:
      tags: [ops]
      operationId: healthz
      summary: Liveness
      security: [{}]
      responses:
        '200':
          description: The process answers.
          content:
            application/json:
              schema:
                type: object
                required: [status]
                properties:
                  status: {const: ok}

  /readyz:
    get:
      tags: [ops]
      operationId: readyz
      summary: Readiness
      description: |
        200 when the store (the embedded SQLite, or the PostgreSQL database the instances
        share) answers and the service is not shutting down; else 503.
      security: [{}]
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema:
                type: object
                required: [status, workers, workers_busy, store]
                properties:
                  status: {const: ready}
                  workers: {type: integer, minimum: 0}
                  workers_busy: {type: integer, minimum: 0}
                  store:
                    description: The store that answered.
                    enum: [sqlite, postgres]
        '503': {$ref: '#/components/responses/Unavailable'}

  /metrics:
    get:
      tags: [ops]
      operationId: metrics
      summary: Prometheus metrics
      description: |
        OpenMetrics text, per instance: `ablation_instance_info{instance,store}`; from the
        store (shared by every instance on one PostgreSQL): `ablation_jobs{state}`,
        `ablation_queue_depth`; of this instance:
        `ablation_queue_capacity`, `ablation_workers`, `ablation_workers_busy`,
        `ablation_sessions`, `ablation_session_steps_total`,
        `ablation_job_duration_seconds` (histogram by final state),
        `ablation_http_requests_total{method,route,status}`,
        `ablation_http_request_duration_seconds` (histogram by route),
        `ablation_http_rate_limited_total` (requests refused by `--rate-limit`),
        `ablation_retention_deleted_total{kind}`, `ablation_deliveries_total{target,outcome}`,
        `ablation_uptime_seconds`.
      responses:
        '200':
          description: Metrics.
          content:
            application/openmetrics-text:
              schema: {type: string}
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '429': {$ref: '#/components/responses/RateLimited'}
        '503': {$ref: '#/components/responses/Unavailable'}

  /openapi.yaml:
    get:
      tags: [ops]
      operationId: openapi
      summary: This document
      security: [{}]
      responses:
        '200':
          description: OpenAPI 3.1, YAML.
          content:
            application/yaml:
              schema: {type: string}

  /:
    get:
      tags: [ops]
      operationId: index
      summary: The UI - new plan
      description: The UI's app (static/index.html, built into the binary); it routes itself in the browser, so the page is deep-linkable. Its scripts, styles and plotting library are the other files of static/, served from the binary at their paths (never under /v1/).
      security: [{}]
      responses:
        '200':
          description: HTML.
          content:
            text/html:
              schema: {type: string}
        '304':
          description: Not modified (the `If-None-Match` ETag is current).

  /jobs:
    get:
      tags: [ops]
      operationId: uiJobs
      summary: The UI - job list
      description: The UI's app (static/index.html, built into the binary); it routes itself in the browser, so the page is deep-linkable. Its scripts, styles and plotting library are the other files of static/, served from the binary at their paths (never under /v1/).
      security: [{}]
      responses:
        '200':
          description: HTML.
          content:
            text/html:
              schema: {type: string}
        '304':
          description: Not modified (the `If-None-Match` ETag is current).

  /jobs/{id}:
    parameters:
      - name: id
        in: path
        required: true
        description: A job or session id; the page itself says when there is none.
        schema: {type: string}
    get:
      tags: [ops]
      operationId: uiJob
      summary: The UI - one job, live, and its result
      description: The UI's app (static/index.html, built into the binary); it routes itself in the browser, so the page is deep-linkable. Its scripts, styles and plotting library are the other files of static/, served from the binary at their paths (never under /v1/).
      security: [{}]
      responses:
        '200':
          description: HTML.
          content:
            text/html:
              schema: {type: string}
        '304':
          description: Not modified (the `If-None-Match` ETag is current).

  /sessions/{id}:
    parameters:
      - name: id
        in: path
        required: true
        description: A job or session id; the page itself says when there is none.
        schema: {type: string}
    get:
      tags: [ops]
      operationId: uiSession
      summary: The UI - a feedback session
      description: The UI's app (static/index.html, built into the binary); it routes itself in the browser, so the page is deep-linkable. Its scripts, styles and plotting library are the other files of static/, served from the binary at their paths (never under /v1/).
      security: [{}]
      responses:
        '200':
          description: HTML.
          content:
            text/html:
              schema: {type: string}
        '304':
          description: Not modified (the `If-None-Match` ETag is current).

components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: A key of `--api-keys-file` or the `--api-key` (only when keys are configured).

  parameters:
    JobId:
      name: id
      in: path
      required: true
      description: The job id (a UUID; anything else is 404).
      schema: {type: string}
    SessionId:
      name: id
      in: path
      required: true
      description: The session id (a UUID; anything else is 404).
      schema: {type: string}
    IdempotencyKey:
      name: Idempotency-Key
      in: header
      required: false
      description: 1 to 255 visible ASCII characters; makes a retried submission safe.
      schema: {type: string, minLength: 1, maxLength: 255, pattern: '^[!-~]+$'}

  responses:
    BadRequest:
      description: Malformed request (not JSON, bad query or header).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Invalid:
      description: |
        Well-formed but invalid; `errors` names every bad field. For jobs and sessions also
        work over the server's limit (type `urn:ablation-planner:problem:work-limit`):
        `errors` names the field to lower (e.g. `planner.k_f`) and says the estimated peak
        memory and the limit (`--max-job-memory`).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Unauthorized:
      description: API keys are configured and `Authorization` carries none of them.
      headers:
        WWW-Authenticate:
          schema: {type: string}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Forbidden:
      description: The API key's scope does not allow the call, or the job or session is another key's.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    RateLimited:
      description: More than `--rate-limit` requests a second from this key (or client IP); retry after `Retry-After` whole seconds (at least 1).
      headers:
        Retry-After:
          schema: {type: integer, minimum: 1}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    NotFound:
      description: Unknown id or name.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Conflict:
      description: Not possible in the resource's current state.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    TooLarge:
      description: The body is larger than the service's body limit.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    UnsupportedMediaType:
      description: The body is not `application/json`.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    QueueFull:
      description: The queue holds `--queue-capacity` jobs, or the key is over `--rate-limit`; retry after `Retry-After` seconds.
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    Unavailable:
      description: Shutting down, the store does not answer, or the request ran past its timeout.
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}

    BadGateway:
      description: |
        A system the request needed (the PACS of `--dicomweb-url`) does not answer or
        answers an error; `detail` says what it said (type
        `urn:ablation-planner:problem:upstream`).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}

  schemas:
    Problem:
      type: object
      description: RFC 9457 problem details.
      required: [type, title, status, detail]
      properties:
        type: {type: string, description: 'A URI; `about:blank` for plain HTTP statuses.'}
        title: {type: string}
        status: {type: integer, minimum: 400, maximum: 599}
        detail: {type: string}
        errors:
          type: array
          description: For validation errors, every bad field.
          items: {$ref: '#/components/schemas/FieldError'}
    DicomwebImport:
      type: object
      description: An RT Structure Set in the PACS, and the import options of an upload.
      additionalProperties: false
      required: [dicomweb, options]
      properties:
        dicomweb:
          type: object
          additionalProperties: false
          required: [study, series]
          properties:
            study: {type: string, description: 'Study Instance UID (digits and dots)', pattern: '^[0-9.]{1,64}$'}
            series: {type: string, description: 'Series Instance UID of a series of one RTSTRUCT', pattern: '^[0-9.]{1,64}$'}
        options:
          type: object
          description: 'The import options, as in an upload: {target, avoid?, frame?, grid?, floor_margin?, avoid_margin?, tissue?, laser?, frame_of_reference_uid?}'
    FieldError:
      type: object
      required: [field, message]
      properties:
        field: {type: string, description: 'A JSON path such as `problem.laser.w` or `problem.objective[3]`; empty for the whole body.'}
        message: {type: string}

    Heights:
      description: Heights on the grid, mm. 2-D problems - one value per x; 3-D - rows `z[iy][ix]`.
      anyOf:
        - type: array
          items: {type: number}
        - type: array
          items:
            type: array
            items: {type: number}
    ObservedHeights:
      description: |
        Measured heights on the grid, mm: the visible top of the surface (docs/model.md, "The
        sensor"). 2-D problems - one value per x; 3-D - rows `z[iy][ix]` or one row-major array.
        `null` is a height the sensor did not see: no information (never read as 0); at least one
        must be a number.
      anyOf:
        - type: array
          items: {type: [number, 'null']}
        - type: array
          items:
            type: array
            items: {type: [number, 'null']}
    ProblemSpec:
      type: object
      description: |
        The problem. No `grid.y` means a 2-D problem. `initial` defaults to flat z = 0;
        `constraint` (the floor never to cut below) may be omitted for no floor; it may rise
        above the objective (that part is unreachable) but not above the initial surface.
        At most 1,000,000 grid points.
      additionalProperties: false
      required: [grid, objective, tissue]
      properties:
        grid:
          type: object
          additionalProperties: false
          required: [x]
          properties:
            x:
              type: array
              minItems: 2
              description: Strictly increasing, mm.
              items: {type: number}
            y:
              type: array
              minItems: 2
              description: Strictly increasing, mm (3-D problems).
              items: {type: number}
        initial: {$ref: '#/components/schemas/Heights'}
        objective: {$ref: '#/components/schemas/Heights'}
        constraint: {$ref: '#/components/schemas/Heights'}
        tissue: {$ref: '#/components/schemas/Tissue'}
        laser: {$ref: '#/components/schemas/Laser'}
        frame:
          type: object
          additionalProperties: false
          required: [origin, u, v]
          description: |
            Where the problem sits in the patient (LPS mm): its point (x, y, z) is
            origin + x u + y v + z w with w = u x v (the laser comes from +w). u and v must be
            orthonormal. Ignored by the physics; written by imaging import, read by export.
          properties:
            origin: {type: array, minItems: 3, maxItems: 3, items: {type: number}}
            u: {type: array, minItems: 3, maxItems: 3, items: {type: number}}
            v: {type: array, minItems: 3, maxItems: 3, items: {type: number}}
        source:
          type: object
          additionalProperties: false
          required: [format, frame_of_reference_uid, planes]
          description: |
            What imaging import read about the source image, for the DICOM exports
            (docs/model.md 7.1); ignored by the physics. `attributes` holds the source's patient
            and study attributes by DICOM keyword (only SpecificCharacterSet, PatientName,
            PatientID, PatientBirthDate, PatientSex, StudyInstanceUID, StudyDate, StudyTime,
            ReferringPhysicianName, StudyID, AccessionNumber, StudyDescription); they are
            copied into the exports and never logged.
          properties:
            format: {type: string, enum: [nifti, rtstruct]}
            frame_of_reference_uid: {type: string, maxLength: 64}
            attributes:
              type: object
              additionalProperties: {type: string}
            planes:
              type: object
              additionalProperties: false
              required: [normal, offsets]
              description: The source's contour planes (unit normal, patient LPS) and their increasing offsets along it, mm.
              properties:
                normal: {type: array, minItems: 3, maxItems: 3, items: {type: number}}
                offsets: {type: array, minItems: 1, maxItems: 100000, items: {type: number}}
            rois:
              type: array
              description: A structure set's imported target and avoid ROIs, as the file gave them.
              items:
                type: object
                additionalProperties: false
                required: [number, name, role, contours]
                properties:
                  number: {type: integer}
                  name: {type: string, maxLength: 64}
                  role: {type: string, enum: [target, avoid]}
                  contours:
                    type: array
                    items: {type: array, minItems: 9, items: {type: number}, description: 'x, y, z triples, patient LPS mm'}
    Tissue:
      type: object
      additionalProperties: false
      required: [beta, phi]
      properties:
        beta: {type: number, exclusiveMinimum: 0, description: 'J/mm^3'}
        phi: {type: number, minimum: 0, description: 'J/mm^2, ablation threshold'}
    Laser:
      type: object
      additionalProperties: false
      description: Every field optional; the defaults are those of `GET /v1/defaults` (`laser`).
      properties:
        w: {type: number, exclusiveMinimum: 0, default: 0.966, description: '1/e^2 beam radius, mm'}
        dt: {type: number, exclusiveMinimum: 0, default: 1.0, description: 'exposure per cut, s'}
        max_power: {type: number, exclusiveMinimum: 0, default: 11.07, description: W}
        order: {type: number, minimum: 1, default: 1.0, description: 'super-Gaussian order P (1 = Gaussian)'}
        power_levels: {$ref: '#/components/schemas/PowerLevels'}
        max_angle: {type: number, minimum: 0, maximum: 1.4, default: 0.35, description: rad}
    Defaults:
      type: object
      required: [seed, planner, laser, control, imports, paging]
      properties:
        seed: {type: integer}
        planner:
          type: object
          description: The settings every kind shares, and each kind's own under its name.
          required: [kind, lambda, eps_c, max_cuts, max_rounds, graph-search, nonlinear-opt]
          properties:
            kind: {type: string}
            lambda: {type: number}
            eps_c: {type: number}
            max_cuts: {type: integer}
            max_rounds: {type: integer}
            graph-search: {type: object, additionalProperties: {type: number}}
            nonlinear-opt:
              type: object
              description: Also `max_starts`, the most `starts` accepted.
              additionalProperties: {type: number}
        laser: {type: object, additionalProperties: {type: number}}
        control:
          type: object
          properties:
            mode: {type: string}
            uncertainty: {type: number}
            excite: {type: number}
            plant: {type: object, additionalProperties: {type: number}}
        imports:
          type: object
          description: floor_margin, avoid_margin (mm), and the default grid's grid_margin and cell (mm).
          additionalProperties: {type: number}
        paging:
          type: object
          description: For `jobs`, `steps` and `audit`, the `default` and `max` page `limit`.
          additionalProperties:
            type: object
            required: [default, max]
            properties:
              default: {type: integer}
              max: {type: integer}
    PowerLevels:
      description: A count (evenly from phi/dt to max_power) or an explicit list in W.
      oneOf:
        - {type: integer, minimum: 1, maximum: 10000}
        - type: array
          minItems: 1
          maxItems: 10000
          items: {type: number, exclusiveMinimum: 0}

    Planner:
      description: The planner and its parameters; every parameter optional, `kind` included (default graph-search), at the `default` given here (the same as `GET /v1/defaults`, `planner`).
      oneOf:
        - $ref: '#/components/schemas/GraphSearch'
        - $ref: '#/components/schemas/NonlinearOpt'
      discriminator:
        propertyName: kind
        mapping:
          graph-search: '#/components/schemas/GraphSearch'
          nonlinear-opt: '#/components/schemas/NonlinearOpt'
    GraphSearch:
      type: object
      additionalProperties: false
      properties:
        kind: {const: graph-search, description: 'the default when `kind` is left out'}
        k_f: {type: integer, minimum: 1, maximum: 5000000, default: 100000, description: 'tree size per round'}
        a: {type: number, minimum: 0, maximum: 64, default: 6.0}
        b: {type: number, minimum: 0, default: 0.5}
        lambda: {type: number, minimum: 1, default: 2.0}
        eps_n: {type: number, exclusiveMinimum: 0, default: 1.0e-6}
        eps_l: {type: number, exclusiveMinimum: 0, default: 1.0e-8}
        theta_max: {type: number, minimum: 0, maximum: 1.4}
        power_levels: {$ref: '#/components/schemas/PowerLevels'}
        target_cost: {type: number, minimum: 0}
        pseudo_constraint: {type: number, minimum: 0, maximum: 1, default: 1.0, description: 'plan against the floor raised this fraction towards the objective (docs/model.md 5.4); 1 never below the objective, 0 = the paper''s algorithm'}
        aim: {type: string, enum: [surface, plane], description: 'surface (default): the beam is aimed through the sampled surface point; plane: through its (x, y) on z = 0, as the paper''s code'}
        debulk: {type: string, enum: [none, nonlinear-opt], description: 'nonlinear-opt: each round the nonlinear planner debulks with vertical cuts, then the search finishes (docs/model.md 5.4 hybrid); none: the paper''s Algorithm 1 alone. Default: nonlinear-opt in feed-forward (none where the nonlinear planner would refuse the problem), none in feedback and sessions'}
        lead_robust: {type: number, minimum: 0, exclusiveMaximum: 0.5, description: 'uncertainty the first cut alone must be safe under (default 0.05 in feedback and sessions, 0 in feed-forward)'}
        robust: {type: number, minimum: 0, exclusiveMaximum: 0.5, description: 'relative tissue uncertainty every cut of the plan must be safe under: feed-forward keeps the box''s low corner above the floor over all rounds (default 0)'}
        eps_c: {type: number, minimum: 0, default: 0.001}
        max_cuts: {type: integer, minimum: 1, default: 10000}
        max_rounds: {type: integer, minimum: 1, default: 500}
    NonlinearOpt:
      type: object
      additionalProperties: false
      required: [kind]
      properties:
        kind: {const: nonlinear-opt}
        lambda: {type: number, minimum: 1, default: 2.0}
        eps_c: {type: number, minimum: 0, default: 0.001}
        max_cuts: {type: integer, minimum: 1, default: 10000}
        max_rounds: {type: integer, minimum: 1, default: 500}
        max_iter: {type: integer, minimum: 1, default: 200}
        starts: {type: integer, minimum: 1, maximum: 5, default: 2}
        tol: {type: number, minimum: 0, default: 1.0e-6}
        pseudo_constraint: {type: number, minimum: 0, maximum: 1, default: 0.0}
        robust: {type: number, minimum: 0, exclusiveMaximum: 0.5, description: 'relative tissue uncertainty every cut of the plan must be safe under: feed-forward keeps the box''s low corner above the floor over all rounds (default 0)'}
        lead_robust: {type: number, minimum: 0, exclusiveMaximum: 0.5, description: 'uncertainty the first cut alone must be safe under (default 0.05 in feedback and sessions, 0 in feed-forward)'}
        max_pairs: {type: integer, minimum: 1, default: 20000000}
    Plant:
      type: object
      description: |
        The built-in plant simulator (docs/model.md, "Plants outside the model"): its true tissue,
        beam and profile, tissue that differs by place or depth, pulse jitter, and its sensor. Every
        draw comes from a stream of the job's seed. A sensor with outliers or dropouts measures
        heights on the grid (the visible top of the surface, some missing), as a depth sensor does;
        otherwise it measures the points.
      additionalProperties: false
      required: [beta, phi]
      properties:
        beta: {type: number, exclusiveMinimum: 0}
        phi: {type: number, minimum: 0}
        w: {type: number, exclusiveMinimum: 0, description: 'the true 1/e^2 beam radius, mm (default the laser''s)'}
        order: {type: number, minimum: 1, maximum: 10, description: 'the true super-Gaussian order P (default the laser''s, 1: Gaussian)'}
        patches:
          type: array
          description: Boxes of other tissue; a point takes the tissue of the first box holding its current position, else the plant's beta and phi.
          items: {$ref: '#/components/schemas/PlantPatch'}
        pulse_jitter: {type: number, minimum: 0, maximum: 1, description: 'each executed cut''s energy is multiplied by max(0, 1 + j N(0, 1))'}
        outlier_rate: {type: number, minimum: 0, maximum: 1, description: 'probability that a measured height is off by +-outlier_mm (sign at random)'}
        outlier_mm: {type: number, minimum: 0, maximum: 1000}
        dropout: {type: number, minimum: 0, exclusiveMaximum: 1, description: 'probability that a measured height is missing'}
        noise_std: {type: number, minimum: 0, maximum: 1000, default: 0.0, description: 'mm, 1 sigma on each z'}
    PlantPatch:
      type: object
      additionalProperties: false
      required: [x, beta, phi]
      properties:
        x: {$ref: '#/components/schemas/Range'}
        y: {$ref: '#/components/schemas/Range'}
        z: {$ref: '#/components/schemas/Range'}
        beta: {type: number, exclusiveMinimum: 0}
        phi: {type: number, minimum: 0}
    Range:
      type: array
      description: '[lo, hi] in problem coordinates, mm, lo <= hi'
      items: {type: number}
      minItems: 2
      maxItems: 2
    Control:
      type: object
      additionalProperties: false
      properties:
        mode: {enum: [feedforward, feedback], default: feedforward}
        plant: {$ref: '#/components/schemas/Plant'}
        identify: {type: boolean, description: 'feedback only (default true there): identify beta and phi online, plan with the estimate, each cut safe for its credible box (docs/model.md 5.5); false plans every cut with the nominal tissue and the fixed lead box, as the paper'}
        uncertainty: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 0.5, default: 0.2, description: 'relative uncertainty of beta and phi the identification starts from'}
        noise_std: {type: number, minimum: 0, maximum: 1000, description: 'the sensor noise sd, mm, when known (default the plant''s; else estimated from residuals)'}
        observe_every: {type: integer, minimum: 1, maximum: 10000, description: 'feedback only: cuts executed between observations, the first n of each re-plan, every one safe for the credible box (default 1 in 2-D; in 3-D one at a time until the estimate settles, then every cut of each re-plan; docs/model.md 5.5)'}
        excite: {type: number, minimum: 0, maximum: 1, default: 0.01, description: 'identifying feedback only: while the estimate''s larger relative sd (beta''s or phi''s) exceeds this, the executed cut is fired stronger, up to the highest power with which no tissue of the credible box cuts a point it moves deeper below the objective; 0 turns it off, and so does a noiseless sensor (docs/model.md 5.5)'}
        replan: {allOf: [{$ref: '#/components/schemas/Replan'}], default: full, description: 'feedback only: how each decision re-plans (default full; repair is opt-in)'}
    Seed:
      type: integer
      minimum: 0
      maximum: 18446744073709551615
      default: 1
      description: Fixes every random draw.

    PlanJob:
      type: object
      description: Exactly one of `problem` and `scenario`.
      additionalProperties: false
      properties:
        problem: {$ref: '#/components/schemas/ProblemSpec'}
        scenario: {type: string, description: 'square-well, sawtooth, two-cut or tumor-3d'}
        planner: {$ref: '#/components/schemas/Planner'}
        control: {$ref: '#/components/schemas/Control'}
        seed: {$ref: '#/components/schemas/Seed'}
        deadline_s:
          type: ['number', 'null']
          exclusiveMinimum: 0
          maximum: 3.2e7
          description: |
            Wall-clock limit of the plan, s, counted from the start of its run. Past it the
            plan stops with its best so far: state `succeeded`, `stats.stop_reason:
            deadline`. The service caps it by `--max-job-s` (default 900). A plan that
            finishes in time is the same with or without it.
        callback:
          type: object
          additionalProperties: false
          required: [url]
          description: |
            A webhook POSTed when the job ends (succeeded, failed or cancelled), signed per
            Standard Webhooks (`webhook-id`, the same on every retry; `webhook-timestamp`;
            `webhook-signature: v1,<base64 HMAC-SHA256 over id.timestamp.body>` keyed by the
            server's `--webhook-secret-file`); body `{type: job.succeeded | job.failed |
            job.cancelled, timestamp, data}`, `data` the job's view with its plan's
            `metrics` (less the histogram), `cuts` and `stop_reason`. A non-2xx answer is
            retried with exponential backoff; see the job's `deliveries`. 422 naming
            `callback.url` when the URL is not under a `--webhook-allow` prefix (or the
            server has none).
          properties:
            url: {type: string, format: uri, description: 'An absolute http or https URL without a user name or password.'}
        deliver:
          type: object
          additionalProperties: false
          description: |
            Exports stored in other systems once the job succeeds. `dicomweb`: each
            export named is stored (STOW-RS) on the server's `--dicomweb-url`; 422 naming
            `deliver.dicomweb` when the server has no PACS configured or the job is not
            planned on an imported problem (the exports need its `source` and `frame`).
          properties:
            dicomweb:
              type: array
              minItems: 1
              items: {enum: [rtstruct, seg]}
    Delivery:
      type: object
      required: [id, target, state, attempts, next_attempt_at, last_error, delivered_at]
      properties:
        id: {type: string, format: uuid, description: 'Also the `webhook-id` of every attempt of a webhook.'}
        target: {enum: [webhook, dicomweb]}
        format: {enum: [rtstruct, seg], description: 'The DICOM export a dicomweb delivery stores.'}
        state: {enum: [pending, delivered, failed]}
        attempts: {type: integer, minimum: 0, description: 'Attempts made so far (one under way included).'}
        next_attempt_at:
          oneOf: [{$ref: '#/components/schemas/Timestamp'}, {type: 'null'}]
          description: When the next attempt is due; null once delivered or failed.
        last_error: {type: ['string', 'null'], description: 'What the receiver answered to the last failed attempt (status and the start of its body), or why the delivery cannot be made.'}
        delivered_at:
          oneOf: [{$ref: '#/components/schemas/Timestamp'}, {type: 'null'}]
        sop_instance_uid: {type: string, description: 'A delivered dicomweb store: the SOP Instance UID the PACS stored.'}
    JobState:
      enum: [queued, running, succeeded, failed, cancelled]
    Timestamp:
      type: string
      format: date-time
    Job:
      type: object
      required: [id, state, created_at, started_at, finished_at, progress, cancel_requested, attempts, submitted_by, links]
      properties:
        id: {type: string, format: uuid}
        state: {$ref: '#/components/schemas/JobState'}
        created_at: {$ref: '#/components/schemas/Timestamp'}
        started_at:
          oneOf: [{$ref: '#/components/schemas/Timestamp'}, {type: 'null'}]
        finished_at:
          oneOf: [{$ref: '#/components/schemas/Timestamp'}, {type: 'null'}]
        progress: {$ref: '#/components/schemas/JobProgress'}
        error: {type: string, description: 'Why a failed job failed (or why a job cancelled before it ran has no result).'}
        cancel_requested: {type: boolean}
        attempts: {type: integer, minimum: 0, description: 'How many times a worker has claimed the job (a run whose process died counts; one handed back at shutdown does not).'}
        scenario: {type: ['string', 'null'], description: 'The scenario the request names; null for a problem given inline.'}
        planner: {type: ['string', 'null'], description: 'The planner kind the request names; null for the default planner.'}
        submitted_by: {type: ['string', 'null'], description: 'The name of the API key that submitted the job; null without keys.'}
        deliveries:
          type: array
          items: {$ref: '#/components/schemas/Delivery'}
          description: |
            What the job owes other systems (its `callback`, its `deliver`) and how far
            each delivery got: on `GET /v1/jobs/{id}`, empty until the job ends (and for a
            job that asks for none); left out of lists and of the submit answer.
        links:
          type: object
          required: [self, result, events]
          properties:
            self: {type: string}
            result: {type: string}
            events: {type: string}
    JobProgress:
      type: object
      required: [round, nodes_expanded, best_cost, cuts, elapsed_s]
      properties:
        round: {type: integer, minimum: 0, description: 'Planning rounds; in feedback, decisions (one per observation, however many cuts each executes).'}
        nodes_expanded: {type: integer, minimum: 0}
        best_cost: {type: ['number', 'null'], description: 'Lowest C* so far; null before the job starts.'}
        cuts: {type: integer, minimum: 0, description: 'Cuts planned (feed-forward) or executed (feedback) so far.'}
        elapsed_s: {type: number, minimum: 0}
    JobPage:
      type: object
      required: [items, next_cursor]
      properties:
        items:
          type: array
          items: {$ref: '#/components/schemas/Job'}
        next_cursor: {type: ['string', 'null'], description: 'Pass as `cursor` for the next page; null on the last.'}

    AuditEntry:
      type: object
      required: [seq, at, actor, client_ip, action, target, status]
      properties:
        seq: {type: integer, minimum: 1, description: 'Insertion order; the paging cursor.'}
        at: {$ref: '#/components/schemas/Timestamp'}
        actor: {type: ['string', 'null'], description: 'The API key''s name; null without keys.'}
        client_ip: {type: ['string', 'null']}
        action: {enum: [submit_job, cancel_job, create_session, observe_session, advance_session, delete_session, import]}
        target: {type: ['string', 'null'], description: 'The job or session id acted on; null where there is none (an import).'}
        status: {type: integer, minimum: 100, maximum: 599}
    AuditPage:
      type: object
      required: [entries, next]
      properties:
        entries:
          type: array
          items: {$ref: '#/components/schemas/AuditEntry'}
        next: {type: ['string', 'null'], description: 'The URL of the next page; null when this page is not full.'}

    Cut:
      type: object
      description: One cut - beam through (x, y, 0), tilted by theta_x / theta_y, at power W for the problem's dt.
      required: [x, power]
      properties:
        x: {type: number}
        y: {type: number, default: 0}
        theta_x: {type: number, default: 0}
        theta_y: {type: number, default: 0}
        power: {type: number, minimum: 0}
    Point:
      type: array
      description: '[x, y, z], mm (2-D: y = 0).'
      minItems: 3
      maxItems: 3
      items: {type: number}
    Histogram:
      type: object
      required: [edges, counts]
      properties:
        edges:
          type: array
          items: {type: number}
        counts:
          type: array
          items: {type: integer, minimum: 0}
    Metrics:
      type: object
      description: docs/model.md section 4.
      required: [mse, rmse, max_abs_error, cost, violating_points, violation_fraction, original_volume,
                 remaining_volume, overcut_volume, remaining_pct, overcut_pct, within_1mm, within_2mm,
                 chamfer, histogram]
      properties:
        mse: {type: number}
        rmse: {type: number}
        max_abs_error: {type: number}
        cost: {type: number, description: 'C* = sum max(0,e)^2 + lambda sum min(0,e)^2'}
        violating_points: {type: integer, minimum: 0}
        violation_fraction: {type: number}
        original_volume: {type: number}
        remaining_volume: {type: number}
        overcut_volume: {type: number}
        remaining_pct: {type: number}
        overcut_pct: {type: number}
        within_1mm: {type: number}
        within_2mm: {type: number}
        chamfer: {type: number}
        histogram: {$ref: '#/components/schemas/Histogram'}
    PlanResult:
      type: object
      required: [cuts, points, metrics, stats]
      properties:
        cuts:
          type: array
          items: {$ref: '#/components/schemas/Cut'}
        points:
          type: array
          description: The final surface in grid order.
          items: {$ref: '#/components/schemas/Point'}
        metrics: {$ref: '#/components/schemas/Metrics'}
        stats:
          type: object
          required: [nodes_expanded, rounds, runtime_s, stop_reason]
          properties:
            nodes_expanded: {type: integer, minimum: 0}
            rounds: {type: integer, minimum: 0, description: 'Planning rounds; in feedback, the decisions that ran the planner.'}
            runtime_s: {type: number, minimum: 0}
            stop_reason: {$ref: '#/components/schemas/StopReason'}
            observations: {type: integer, minimum: 0, description: 'Feedback only: measurements taken, one per executed batch (one per cut unless `control.observe_every` batches them); absent in feed-forward.'}
        identification:
          type: object
          description: Feedback with `control.identify`; the tissue estimate at the end and after every cut.
          required: [beta, phi, beta_sd, phi_sd, bounds, history]
          properties:
            beta: {type: number}
            phi: {type: number}
            beta_sd: {type: number}
            phi_sd: {type: number}
            bounds: {type: object, description: 'the credible box {beta: {lo, hi}, phi: {lo, hi}} of the last decision'}
            shape: {$ref: '#/components/schemas/ShapeEstimate'}
            history:
              type: array
              items:
                type: object
                required: [cuts, beta, phi, beta_sd, phi_sd]
                properties:
                  cuts: {type: integer, minimum: 0}
                  beta: {type: number}
                  phi: {type: number}
                  beta_sd: {type: number}
                  phi_sd: {type: number}
        model_check: {$ref: '#/components/schemas/ModelCheck'}
    ModelCheck:
      type: object
      description: Feedback only. Whether the model explains the observations (docs/model.md 5.6) - the mean normalised innovation squared over the last 5 observations against its chi-square bound - and whether the laser's own crater shape still holds.
      required: [status, statistic, threshold, since_step]
      properties:
        status: {enum: [consistent, mismatch]}
        statistic: {type: number, minimum: 0}
        threshold: {type: number, minimum: 0}
        since_step: {type: integer, minimum: 0, description: 'The observation since which the status holds (0 - from the start).'}
        cause: {enum: [residuals, shape], description: 'With mismatch only - residuals (the model in use does not explain the observations; the controller cuts more cautiously) or shape (the identification rejected the laser''s own crater shape, a focus shift say, and explains the observations with the shape it found).'}
    ShapeEstimate:
      type: object
      description: The crater shape in use (beam radius w, super-Gaussian order) and the ranges of the credible shapes.
      required: [w, order, w_box, order_box]
      properties:
        w: {type: number}
        order: {type: number}
        w_box: {type: object, required: [lo, hi], properties: {lo: {type: number}, hi: {type: number}}}
        order_box: {type: object, required: [lo, hi], properties: {lo: {type: number}, hi: {type: number}}}
    StopReason:
      description: |
        Why a plan stopped. `deadline`: a job past its `deadline_s` or the server's
        `--max-job-s` (its best plan so far), or a session step whose re-plan ran past
        `--max-step-s` without finding a cut worth executing.
      enum: [converged, max_cuts, max_rounds, cancelled, deadline]

    SessionRequest:
      type: object
      description: Exactly one of `problem` and `scenario`.
      additionalProperties: false
      properties:
        problem: {$ref: '#/components/schemas/ProblemSpec'}
        scenario: {type: string}
        planner: {$ref: '#/components/schemas/Planner'}
        seed: {$ref: '#/components/schemas/Seed'}
        plant: {$ref: '#/components/schemas/Plant'}
        identify: {type: boolean, description: 'feedback only (default true there): identify beta and phi online, plan with the estimate, each cut safe for its credible box (docs/model.md 5.5); false plans every cut with the nominal tissue and the fixed lead box, as the paper'}
        uncertainty: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 0.5, default: 0.2, description: 'relative uncertainty of beta and phi the identification starts from'}
        noise_std: {type: number, minimum: 0, maximum: 1000, description: 'the sensor noise sd, mm, when known (default the plant''s; else estimated from residuals)'}
        observe_every: {type: integer, minimum: 1, maximum: 10000, description: 'cuts executed between observations, the first n of each re-plan, every one safe for the credible box (default 1 in 2-D; in 3-D one at a time until the estimate settles, then every cut of each re-plan; docs/model.md 5.5)'}
        excite: {type: number, minimum: 0, maximum: 1, default: 0.01, description: 'identifying sessions only: while the estimate''s larger relative sd (beta''s or phi''s) exceeds this, the cut a step answers is fired stronger, up to the highest power with which no tissue of the credible box cuts a point it moves deeper below the objective; 0 turns it off, and so does a noiseless sensor (docs/model.md 5.5)'}
        replan: {allOf: [{$ref: '#/components/schemas/Replan'}], default: full, description: 'how each step re-plans (default full; repair is opt-in)'}
    Observation:
      type: object
      description: Exactly one of `heights` and `points`.
      additionalProperties: false
      properties:
        heights: {$ref: '#/components/schemas/ObservedHeights'}
        points:
          type: array
          description: One point per grid point, in grid order.
          items: {$ref: '#/components/schemas/Point'}
        step: {type: integer, minimum: 0, description: 'Cuts executed including those observed (cuts_done + the length of next_cuts).'}
    Step:
      type: object
      required: [session_id, step, at, cut, cuts, observed, metrics, done, reason, next_cut, next_cuts,
                 predicted_cost, work, estimate, replanned, model_check]
      properties:
        session_id: {type: string, format: uuid}
        step: {type: integer, minimum: 1, description: 'Cuts executed after this step.'}
        at: {$ref: '#/components/schemas/Timestamp'}
        cut: {$ref: '#/components/schemas/Cut'}
        cuts:
          type: array
          description: Every cut this step executed before its observation, in order (`cut` is the first; more than one with `observe_every`).
          items: {$ref: '#/components/schemas/Cut'}
        observed:
          type: array
          description: The points observed (as posted, or as the plant measured them); for heights, the points the controller believes after reading them (a height map does not say where each point is). `metrics` are of these.
          items: {$ref: '#/components/schemas/Point'}
        metrics: {$ref: '#/components/schemas/Metrics'}
        done: {type: boolean}
        reason:
          oneOf: [{$ref: '#/components/schemas/StopReason'}, {type: 'null'}]
        next_cut:
          oneOf: [{$ref: '#/components/schemas/Cut'}, {type: 'null'}]
        next_cuts:
          type: array
          description: The cuts to execute before the next observation, in order (`next_cut` is the first; more than one with `observe_every`); empty once done.
          items: {$ref: '#/components/schemas/Cut'}
        predicted_cost: {type: number}
        work: {type: integer, minimum: 0}
        estimate:
          description: With `identify`, the tissue estimate this decision planned with and the credible box its cut was kept safe for; null without.
          oneOf: [{$ref: '#/components/schemas/Estimate'}, {type: 'null'}]
        replanned:
          description: 'How this decision re-planned: `repair` (the rest of the last plan, repaired) or `full` (a full plan: `replan: full`, or a repair that fell short); null where no plan ran (a budget ended the session) and in steps stored before plan repair (docs/model.md, "Plan repair").'
          oneOf: [{$ref: '#/components/schemas/Replan'}, {type: 'null'}]
        model_check:
          description: With `identify`, the model check after this observation; null without.
          oneOf: [{$ref: '#/components/schemas/ModelCheck'}, {type: 'null'}]
    Replan:
      type: string
      enum: [full, repair]
      description: 'How a feedback decision re-plans: `repair` keeps the rest of the last plan, re-simulates it from the observed surface, keeps the cuts still safe and gaining, searches locally where the observation departed, and plans in full only when that falls clearly short; `full` plans from scratch after every observation (docs/model.md, "Plan repair").'
    Estimate:
      type: object
      required: [beta, phi, beta_sd, phi_sd, box]
      properties:
        beta: {type: number}
        phi: {type: number}
        beta_sd: {type: number, minimum: 0}
        phi_sd: {type: number, minimum: 0}
        box:
          type: object
          description: The credible box (3 sd each side, never wider than the prior box), as [lo, hi] pairs.
          required: [beta, phi]
          properties:
            beta: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
            phi: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
        shape: {$ref: '#/components/schemas/ShapeEstimate'}
        model_check: {$ref: '#/components/schemas/ModelCheck'}
    Session:
      type: object
      required: [id, state, created_at, updated_at, scenario, planner, seed, plant, submitted_by, cuts_done,
                 next_cut, next_cuts, done, reason, predicted_cost, work, initial_metrics, last_step, observations,
                 steps_total, links]
      properties:
        id: {type: string, format: uuid}
        state: {enum: [active, done]}
        created_at: {$ref: '#/components/schemas/Timestamp'}
        updated_at: {$ref: '#/components/schemas/Timestamp'}
        scenario: {type: ['string', 'null']}
        planner: {type: string}
        seed: {$ref: '#/components/schemas/Seed'}
        plant: {type: boolean}
        submitted_by: {type: ['string', 'null'], description: 'The name of the API key that created the session; null without keys.'}
        cuts_done: {type: integer, minimum: 0, description: 'Cuts executed so far (every cut of every executed batch).'}
        next_cut:
          oneOf: [{$ref: '#/components/schemas/Cut'}, {type: 'null'}]
        next_cuts:
          type: array
          description: The cuts to execute before the next observation (`next_cut` first); empty once done.
          items: {$ref: '#/components/schemas/Cut'}
        done: {type: boolean}
        reason:
          oneOf: [{$ref: '#/components/schemas/StopReason'}, {type: 'null'}]
        predicted_cost: {type: ['number', 'null']}
        work: {type: integer, minimum: 0}
        initial_metrics: {$ref: '#/components/schemas/Metrics'}
        identification:
          description: With `identify`, the current tissue estimate and its credible box; null without.
          oneOf: [{$ref: '#/components/schemas/Estimate'}, {type: 'null'}]
        last_step:
          description: The latest step; null before the first.
          oneOf: [{$ref: '#/components/schemas/Step'}, {type: 'null'}]
        observations: {type: integer, minimum: 0, description: 'Steps recorded so far, one per observation posted or advance (the items at `links.steps`): fewer than `cuts_done` where a step executes a batch (`observe_every`). Steps are numbered by the cuts done after them.'}
        steps_total: {type: integer, minimum: 0, deprecated: true, description: 'Deprecated: the same as `cuts_done`, which it has always counted (it equals the number of steps only when one cut is observed at a time). Read `observations` for the steps and `cuts_done` for the cuts.'}
        links:
          type: object
          required: [self, observations, advance, steps]
          properties:
            self: {type: string}
            observations: {type: string}
            advance: {type: string}
            steps: {type: string, description: 'The steps, paged with `?limit=N&after=K`.'}
    StepPage:
      type: object
      required: [items, next]
      properties:
        items:
          type: array
          items: {$ref: '#/components/schemas/Step'}
        next: {type: ['string', 'null'], description: 'The URL of the next page; null on the last.'}

    SimulateRequest:
      type: object
      description: Exactly one of `problem` and `scenario`.
      additionalProperties: false
      required: [cuts]
      properties:
        problem: {$ref: '#/components/schemas/ProblemSpec'}
        scenario: {type: string}
        cuts:
          type: array
          items: {$ref: '#/components/schemas/Cut'}
        lambda: {type: number, minimum: 1, default: 2}
    SimulateResult:
      type: object
      required: [points, metrics]
      properties:
        points:
          type: array
          items: {$ref: '#/components/schemas/Point'}
        metrics: {$ref: '#/components/schemas/Metrics'}
    ScenarioInfo:
      type: object
      required: [name, dims, points, description]
      properties:
        name: {type: string}
        dims: {enum: [2, 3]}
        points: {type: integer, minimum: 1}
        description: {type: string}

    Inspection:
      description: What an image file holds (`format` tells which).
      oneOf:
        - type: object
          required: [format, dims, labels]
          properties:
            format: {const: nifti}
            dims:
              type: array
              minItems: 3
              maxItems: 3
              items: {type: integer, minimum: 1}
            labels:
              type: array
              description: Every non-zero label, ascending.
              items:
                type: object
                required: [label, voxels]
                properties:
                  label: {type: integer}
                  voxels: {type: integer, minimum: 1}
        - type: object
          required: [format, rois]
          properties:
            format: {const: rtstruct}
            rois:
              type: array
              items:
                type: object
                required: [number, name, closed_contours, ignored_contours]
                properties:
                  number: {type: integer}
                  name: {type: string}
                  closed_contours: {type: integer, minimum: 0, description: 'CLOSED_PLANAR contours; only an ROI with some can be a target or avoid region'}
                  ignored_contours: {type: integer, minimum: 0, description: 'POINT and OPEN_PLANAR contours, which an import ignores'}
